"""BOG's triplane + voxel textures: GL sampling against a per-point loop, the channel order,
8-bit texels that export exactly, sparse gradients, initialisation from vertex colours."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pipeline import volume_textures as vt
from pipeline.appearance_fitting import to_uint8
from pipeline.contraction import contract

# Jitted once here: op-by-op dispatch compiles every primitive for every new shape.
features = jax.jit(vt.features, static_argnums=3)
sample_planes = jax.jit(vt.sample_planes)
sample_voxels = jax.jit(vt.sample_voxels)
shade_points = jax.jit(vt.shade_points)
logit_texel = jax.jit(vt.logit_texel)
byte_texel = jax.jit(vt.byte_texel)


def gl_taps(s: float, size: int) -> list[tuple[int, float]]:
    """Reference GL LINEAR + CLAMP_TO_EDGE along one axis: [(texel, weight)] x 2."""
    x = s * size - 0.5
    low = math.floor(x)
    frac = x - low
    return [(min(max(low, 0), size - 1), 1.0 - frac), (min(max(low + 1, 0), size - 1), frac)]


def gl_sample(planes: np.ndarray, voxels: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Reference: [N, 4, C] samples (planes xy, xz, yz, then voxels), one point at a time."""
    out = np.zeros((len(z), 4, planes.shape[-1]))
    for n, point in enumerate(z):
        s = (point + 2.0) / 4.0
        for k, (a, b) in enumerate([(0, 1), (0, 2), (1, 2)]):
            for j, wj in gl_taps(s[b], planes.shape[1]):
                for i, wi in gl_taps(s[a], planes.shape[2]):
                    out[n, k] += wi * wj * planes[k, j, i]
        for kz, wz in gl_taps(s[2], voxels.shape[0]):
            for jy, wy in gl_taps(s[1], voxels.shape[1]):
                for ix, wx in gl_taps(s[0], voxels.shape[2]):
                    out[n, 3] += wx * wy * wz * voxels[kz, jy, ix]
    return out


def reference_rgb(planes, voxels, z, dirs) -> np.ndarray:
    """Reference decoding and shading [N, 3] of float texels at contracted points."""
    samples = gl_sample(planes, voxels, z)
    u = 1.0 / (1.0 + np.exp(-vt.FEATURE_SCALE * (2.0 * samples.sum(axis=1) - 4.0)))
    rgb = u[:, :3].copy()
    for lobe in range(3):
        c = 3 + 7 * lobe
        mean = 2.0 * u[:, c : c + 3] - 1.0
        mean /= np.linalg.norm(mean, axis=1, keepdims=True)
        sharpness = np.exp(np.log(0.5) + u[:, c + 6] * (np.log(128.0) - np.log(0.5)))
        weight = np.exp(sharpness * (np.sum(mean * dirs, axis=1) - 1.0))
        rgb += weight[:, None] * u[:, c + 3 : c + 6]
    return np.clip(rgb, 0.0, 1.0)


def random_tables(P=5, V=4, seed=0):
    rng = np.random.default_rng(seed)
    return (
        rng.uniform(size=(3, P, P, vt.CHANNELS)).astype(np.float32),
        rng.uniform(size=(V, V, V, vt.CHANNELS)).astype(np.float32),
    )


def random_points(count=40, seed=1) -> np.ndarray:
    """Contracted points over the whole cube, its faces and corners included."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(-2.0, 2.0, (count, 3))
    z[:4] = [[-2, -2, -2], [2, 2, 2], [-2, 2, 0.3], [1.99, -1.99, 0.0]]
    return z.astype(np.float32)


def test_sampling_matches_a_per_point_gl_loop():
    planes, voxels = random_tables()
    z = random_points()
    want = gl_sample(planes, voxels, z)
    got_planes = np.asarray(sample_planes(planes, jnp.asarray(z)))
    got_voxels = np.asarray(sample_voxels(voxels, jnp.asarray(z)))
    np.testing.assert_allclose(got_planes, want[:, :3], atol=1e-5)
    np.testing.assert_allclose(got_voxels, want[:, 3], atol=1e-5)


def test_texel_centres_return_the_texel_and_edges_clamp():
    planes, voxels = random_tables(P=6, V=4)
    i, j, k = 2, 3, 1
    # Voxel texel (x i, y j, z k) of V = 4 is centred at (i + 0.5) / 4 -> z = 4 s - 2.
    centre = np.array([[(i + 0.5) - 2.0, (j + 0.5) - 2.0, (k + 0.5) - 2.0]], np.float32)
    np.testing.assert_allclose(sample_voxels(voxels, centre)[0], voxels[k, j, i], atol=1e-6)
    # Plane xy texel (i along x, j along y) of P = 6 at z = 4 (i + 0.5) / 6 - 2.
    on_plane = np.array([[4 * (1 + 0.5) / 6 - 2, 4 * (5 + 0.5) / 6 - 2, 0.0]], np.float32)
    np.testing.assert_allclose(sample_planes(planes, on_plane)[0, 0], planes[0, 5, 1], atol=1e-6)
    corner = np.array([[-2.0, -2.0, -2.0], [-1.9, -1.9, -1.9]], np.float32)  # within half a texel
    np.testing.assert_allclose(sample_voxels(voxels, corner), voxels[[0, 0], 0, 0], atol=1e-6)
    np.testing.assert_allclose(sample_planes(planes, corner)[:, 2], planes[[2, 2], 0, 0])


def test_shading_matches_the_reference_decoding():
    planes, voxels = random_tables()
    z = random_points()
    dirs = np.random.default_rng(2).normal(size=(len(z), 3))
    dirs = (dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).astype(np.float32)
    got = np.asarray(shade_points(planes, voxels, jnp.asarray(z), jnp.asarray(dirs)))
    np.testing.assert_allclose(got, reference_rgb(planes, voxels, z, dirs), atol=2e-5)


def test_channel_order_is_the_documented_one():
    f = jnp.arange(vt.CHANNELS, dtype=jnp.float32)[None] / 10.0 - 1.0
    codes = vt.codes_from_features(f)
    u = np.asarray(jax.nn.sigmoid(f))[0]
    names = {name: u[c] for c, name in enumerate(vt.CHANNEL_NAMES)}
    for lobe in range(vt.LOBES):
        for k, axis in enumerate("xyz"):
            assert codes["mean"][0, lobe, k] == names[f"sg_mean_{lobe}.{axis}"]
        for k, axis in enumerate("rgb"):
            assert codes["colour"][0, lobe, k] == names[f"sg_color_{lobe}.{axis}"]
        assert codes["sharpness"][0, lobe] == names[f"sg_scale_{lobe}"]
    assert [codes["diffuse"][0, k] for k in range(3)] == [names[f"diffuse.{a}"] for a in "rgb"]
    assert vt.CHANNELS == 24 and vt.GROUPS == 6 and len(set(vt.CHANNEL_NAMES)) == 24


def test_neutral_texels_add_nothing_and_the_feature_spans_four_scales():
    z = jnp.asarray(random_points())
    half = (np.full((3, 4, 4, 24), 0.5, np.float32), np.full((2, 2, 2, 24), 0.5, np.float32))
    assert not np.asarray(features(*half, z)).any()
    ones = (np.ones((3, 4, 4, 24), np.float32), np.ones((2, 2, 2, 24), np.float32))
    np.testing.assert_allclose(features(*ones, z), 4 * vt.FEATURE_SCALE)


def test_exported_bytes_sample_to_exactly_what_training_renders():
    rng = np.random.default_rng(3)
    logits = {
        "planes": rng.normal(0, 2, (3, 7, 7, 24)).astype(np.float32),
        "voxels": rng.normal(0, 2, (5, 5, 5, 24)).astype(np.float32),
    }
    exported = to_uint8(logits)
    z = jnp.asarray(random_points())
    ulp = np.finfo(np.float32).eps
    for key in logits:
        texels = np.asarray(logit_texel(logits[key]))
        # The bytes are exactly the training texel x 255; the texels equal byte / 255 to
        # float32's last bit (XLA's vectorised x / 255 is not always correctly rounded).
        np.testing.assert_array_equal(np.round(texels * 255.0).astype(np.uint8), exported[key])
        np.testing.assert_allclose(texels, byte_texel(exported[key]), rtol=ulp, atol=0)
    trained = features(logits["planes"], logits["voxels"], z, vt.logit_texel)
    drawn = features(exported["planes"], exported["voxels"], z, vt.byte_texel)
    np.testing.assert_allclose(trained, drawn, rtol=0, atol=8 * 4 * vt.FEATURE_SCALE * ulp)


def test_gradient_reaches_only_the_texels_a_point_touches():
    P, V = 6, 5
    rng = np.random.default_rng(4)
    logits = (rng.normal(size=(3, P, P, 24)).astype(np.float32),
              rng.normal(size=(V, V, V, 24)).astype(np.float32))  # fmt: skip
    z = np.array([[0.37, -1.21, 0.83]], np.float32)
    weights = jnp.asarray(rng.normal(size=(1, 24)).astype(np.float32))

    def loss(planes, voxels):
        return jnp.sum(vt.features(planes, voxels, jnp.asarray(z), vt.logit_texel) * weights)

    grads = jax.jit(jax.grad(loss, (0, 1)))(*logits)
    g_planes, g_voxels = (np.abs(np.asarray(g)).sum(-1) > 0 for g in grads)
    s = (z[0] + 2) / 4
    want_planes = np.zeros((3, P, P), bool)
    for k, (a, b) in enumerate([(0, 1), (0, 2), (1, 2)]):
        for j, _ in gl_taps(s[b], P):
            for i, _ in gl_taps(s[a], P):
                want_planes[k, j, i] = True
    want_voxels = np.zeros((V, V, V), bool)
    for kz, _ in gl_taps(s[2], V):
        for jy, _ in gl_taps(s[1], V):
            for ix, _ in gl_taps(s[0], V):
                want_voxels[kz, jy, ix] = True
    np.testing.assert_array_equal(g_planes, want_planes)
    np.testing.assert_array_equal(g_voxels, want_voxels)
    assert want_planes.sum() == 12 and want_voxels.sum() == 8


def test_surface_points_contract_the_barycentric_blend():
    vertices = np.array([[0, 0, 0], [3, 0, 0], [0, 3, 0], [0.2, 0.1, 0.3]], np.float32)
    corners = np.array([[0, 1, 2], [0, 3, 3]], np.int32)
    bary = np.array([[0.2, 0.5, 0.3], [0.5, 0.25, 0.25]], np.float32)
    got = np.asarray(vt.surface_points(vertices, corners, bary))
    want = contract(np.einsum("nk,nkc->nc", bary, vertices[corners]))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert np.linalg.norm(got[0]) > 1.0 and np.allclose(got[1], [0.1, 0.05, 0.15])


def _sphere_points(count=3000, seed=5):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(count, 3))
    return 0.8 * points / np.linalg.norm(points, axis=1, keepdims=True)


def test_init_params_starts_from_the_vertex_colours():
    points = _sphere_points()
    colour = np.clip(0.5 + 0.4 * points * [1.0, -1.0, 0.5], 0.05, 0.95)
    clear = np.array([0.2, 0.4, 0.6])
    params = vt.init_params(8, 16, points, colour, clear, seed=0)
    assert params["planes"].shape == (3, 8, 8, 24) and params["voxels"].shape == (16, 16, 16, 24)
    assert all(value.dtype == np.float32 for value in params.values())
    z = jnp.asarray(contract(points).astype(np.float32))
    codes = vt.codes_from_features(features(params["planes"], params["voxels"], z, vt.logit_texel))
    assert np.abs(np.asarray(codes["diffuse"]) - colour).mean() < 0.02
    np.testing.assert_allclose(codes["colour"], vt.INIT_LOBE_COLOUR, atol=2e-3)
    np.testing.assert_allclose(codes["sharpness"], 0.5, atol=0.02)
    mean = 2 * np.asarray(codes["mean"]) - 1  # one direction per lobe, everywhere
    mean /= np.linalg.norm(mean, axis=-1, keepdims=True)
    np.testing.assert_allclose(mean, np.broadcast_to(mean[:1], mean.shape), atol=0.02)
    assert np.abs(np.einsum("lc,kc->lk", mean[0], mean[0]) - np.eye(3)).max() > 0.01
    # Voxels far from every vertex are neutral: diffuse code 0.5.
    far = jnp.asarray([[1.9, 1.9, 1.9], [0.0, 0.0, 0.0]], jnp.float32)
    f = features(params["planes"], params["voxels"], far, vt.logit_texel)
    np.testing.assert_allclose(vt.codes_from_features(f)["diffuse"], 0.5, atol=0.01)
    np.testing.assert_allclose(jax.nn.sigmoid(params["clear"]), clear, atol=1e-6)


def test_init_params_is_deterministic_for_a_seed():
    points = _sphere_points(200)
    colour = np.full((200, 3), 0.3)
    a, b, c = (vt.init_params(4, 6, points, colour, np.zeros(3), seed=s) for s in (1, 1, 2))
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["voxels"], c["voxels"])


def test_splat_of_a_constant_is_that_constant_where_weighted():
    points = contract(_sphere_points(500))
    mean, weight = vt.splat_voxels(points, np.full((500, 2), [0.25, 0.75]), 8)
    np.testing.assert_allclose(mean[weight > 0], np.full(((weight > 0).sum(), 2), [0.25, 0.75]))
    assert weight.sum() == pytest.approx(500, rel=1e-5) and (weight == 0).any()


def test_vertex_diffuse_is_the_decoded_diffuse_at_the_vertices():
    rng = np.random.default_rng(6)
    planes = rng.integers(0, 256, (3, 6, 6, 24), dtype=np.uint8)
    voxels = rng.integers(0, 256, (4, 4, 4, 24), dtype=np.uint8)
    vertices = rng.normal(size=(70, 3)).astype(np.float32)
    z = jnp.asarray(contract(vertices))
    want = vt.codes_from_features(features(planes, voxels, z, vt.byte_texel))["diffuse"]
    np.testing.assert_allclose(
        vt.vertex_diffuse(planes, voxels, vertices, chunk=32), want, atol=1e-5
    )
