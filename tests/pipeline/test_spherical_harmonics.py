"""Real spherical harmonics are orthonormal on the sphere."""

import jax.numpy as jnp
import numpy as np
import pytest

from pipeline.spherical_harmonics import sh_encode


def sphere_quadrature(n_theta=64, n_phi=128):
    """Gauss-Legendre in cos(theta) times uniform phi: exact for these low degrees."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    cos_t, ph = np.meshgrid(x, phi, indexing="ij")
    sin_t = np.sqrt(1 - cos_t**2)
    dirs = np.stack([sin_t * np.cos(ph), sin_t * np.sin(ph), cos_t], axis=-1).reshape(-1, 3)
    weights = np.repeat(w, n_phi) * (2 * np.pi / n_phi)
    return dirs, weights


@pytest.mark.parametrize("degree", [1, 2, 3, 4])
def test_basis_is_orthonormal(degree):
    dirs, weights = sphere_quadrature()
    values = np.asarray(sh_encode(jnp.asarray(dirs, dtype=jnp.float32), degree), dtype=np.float64)
    assert values.shape == (len(dirs), degree * degree)
    gram = (values * weights[:, None]).T @ values
    np.testing.assert_allclose(gram, np.eye(degree * degree), atol=2e-5)


def test_bad_degree():
    with pytest.raises(ValueError):
        sh_encode(jnp.zeros((1, 3)), 5)
