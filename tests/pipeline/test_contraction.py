"""Scene contraction: inverse, range, and finite gradients everywhere."""

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.contraction import contract, uncontract


def brute_force_contract(x: np.ndarray) -> np.ndarray:
    out = np.empty_like(x)
    for i, p in enumerate(x):
        r = np.linalg.norm(p)
        out[i] = p if r <= 1 else (2 - 1 / r) * p / r
    return out


def test_contract_matches_brute_force():
    x = np.random.default_rng(0).normal(size=(500, 3)) * np.logspace(-3, 3, 500)[:, None]
    np.testing.assert_allclose(contract(x), brute_force_contract(x), rtol=1e-12, atol=1e-15)


def test_contract_range_and_identity_inside():
    x = np.random.default_rng(1).normal(size=(1000, 3)) * 1e4
    assert np.all(np.linalg.norm(contract(x), axis=-1) < 2.0)
    inside = np.random.default_rng(2).uniform(-0.5, 0.5, size=(100, 3))
    np.testing.assert_array_equal(contract(inside), inside)


def test_uncontract_inverts_contract():
    x = np.random.default_rng(3).normal(size=(1000, 3)) * np.logspace(-2, 2, 1000)[:, None]
    np.testing.assert_allclose(uncontract(contract(x)), x, rtol=1e-9, atol=1e-12)
    z = np.random.default_rng(4).uniform(-1.15, 1.15, size=(1000, 3))
    np.testing.assert_allclose(contract(uncontract(z)), z, rtol=1e-9, atol=1e-12)


def test_uncontract_clamps_the_boundary():
    z = np.array([[2.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    x = uncontract(z)
    assert np.all(np.isfinite(x)) and np.all(np.linalg.norm(x, axis=-1) > 1e5)


def test_gradients_are_finite():
    special = jnp.array(
        [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, -1.0, 0.0],
            [0.6, 0.8, 0.0],
            [1e-20, 0, 0],
            [3.0, 4.0, 0.0],
            [1e6, 0.0, 0.0],
        ]
    )
    for fn in (contract, uncontract):
        jac = jax.vmap(jax.jacfwd(lambda p, fn=fn: fn(p, xp=jnp)))(special)
        assert jnp.all(jnp.isfinite(jac)), fn.__name__
        grad = jax.vmap(jax.grad(lambda p, fn=fn: jnp.sum(fn(p, xp=jnp))))(special)
        assert jnp.all(jnp.isfinite(grad)), fn.__name__


def test_jacobian_is_continuous_across_the_unit_sphere():
    jac = jax.jacfwd(lambda p: contract(p, xp=jnp))
    inner = jac(jnp.array([1.0 - 1e-6, 0.0, 0.0]))
    outer = jac(jnp.array([1.0 + 1e-6, 0.0, 0.0]))
    np.testing.assert_allclose(inner, outer, atol=1e-4)
