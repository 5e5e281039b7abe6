import jax.numpy as jnp
import numpy as np

from pipeline.spherical_gaussians import (
    NEAR_LOBES,
    SHARPNESS_MAX,
    SHARPNESS_MIN,
    decode,
    interpolate,
    lobe_mask,
    near_faces,
    shade,
)


def _random_codes(rng, n: int) -> dict:
    return {
        "diffuse": rng.random((n, 3), np.float32) * 0.5,
        "mean": rng.random((n, NEAR_LOBES, 3), np.float32),
        "colour": rng.random((n, NEAR_LOBES, 3), np.float32) * 0.3,
        "sharpness": rng.random((n, NEAR_LOBES), np.float32),
    }


def _brute_force(codes: dict, dirs: np.ndarray, lobes: np.ndarray) -> np.ndarray:
    out = np.zeros((len(dirs), 3))
    for n in range(len(dirs)):
        rgb = codes["diffuse"][n].astype(np.float64)
        for i in range(lobes[n]):
            mu = 2 * codes["mean"][n, i] - 1
            mu = mu / np.linalg.norm(mu)
            lam = SHARPNESS_MIN * (SHARPNESS_MAX / SHARPNESS_MIN) ** codes["sharpness"][n, i]
            rgb = rgb + codes["colour"][n, i] * np.exp(lam * (mu @ dirs[n] - 1))
        out[n] = np.clip(rgb, 0, 1)
    return out


def test_shade_matches_the_formula_with_near_and_far_lobes():
    rng = np.random.default_rng(0)
    codes = _random_codes(rng, 200)
    dirs = rng.normal(size=(200, 3)).astype(np.float32)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    near = rng.random(200) < 0.5
    got = shade({k: jnp.asarray(v) for k, v in codes.items()}, dirs, lobe_mask(jnp.asarray(near)))
    expected = _brute_force(codes, dirs, np.where(near, NEAR_LOBES, 1))
    assert np.allclose(np.asarray(got), expected, atol=1e-5)


def test_decode_ranges():
    codes = {
        "diffuse": jnp.zeros((2, 3)),
        "mean": jnp.asarray([[[1.0, 0.5, 0.5]] * 3, [[0.0, 0.0, 1.0]] * 3]),
        "colour": jnp.zeros((2, 3, 3)),
        "sharpness": jnp.asarray([[0.0] * 3, [1.0] * 3]),
    }
    sg = decode(codes)
    assert np.allclose(np.linalg.norm(np.asarray(sg["mean"]), axis=-1), 1.0)
    assert np.allclose(np.asarray(sg["mean"][0, 0]), [1.0, 0.0, 0.0])
    assert np.allclose(np.asarray(sg["sharpness"][:, 0]), [SHARPNESS_MIN, SHARPNESS_MAX])


def test_interpolate_weighs_the_corners():
    values = {"diffuse": jnp.asarray([[0.0, 0, 0], [1.0, 1, 1], [0.0, 0.5, 1.0]])}
    out = interpolate(values, jnp.asarray([[0, 1, 2]]), jnp.asarray([[0.2, 0.3, 0.5]]))
    assert np.allclose(np.asarray(out["diffuse"][0]), [0.3, 0.55, 0.8])


def test_near_faces_need_every_vertex_in_the_unit_ball():
    vertices = np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.9, 0], [2.0, 0, 0]], np.float32)
    faces = np.array([[0, 1, 2], [0, 1, 3]])
    assert near_faces(vertices, faces).tolist() == [True, False]
