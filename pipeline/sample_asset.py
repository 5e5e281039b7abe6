"""A `BakedAsset` of the bundled sample scene made straight from its ground truth, no training:
the scene the viewer's tests and `kiln bench viewer` draw, in seconds and always the same.

Geometry is the sample's own triangle mesh (pipeline/sample_scene.py), optionally subdivided
(each level splits every face in four) to reach the face counts real bakes have. Appearance is
per-vertex codes in the exporter's 8-bit layout: the diffuse code is the sample's procedural
texture shaded head on (lit, in sRGB); the lobes have means around the vertex normal, colours
and sharpnesses drawn from a seeded generator, so every attribute, lobe and decoding the viewer
reads varies from vertex to vertex. Faces inside the unit ball get 3 lobes, the rest 1, as the
appearance stage decides. The orbit cameras come along in `extras["cameras"]`.
"""

from __future__ import annotations

import numpy as np
import trimesh

from pipeline.baked_asset import BakedAsset
from pipeline.cameras import Camera
from pipeline.procedural_texture import material_table, run_chunked, surface_colour
from pipeline.sample_scene import (
    LIGHT_DIRECTION,
    MATERIALS,
    build_scene,
    encode_srgb,
    orbit_cameras,
    vertex_normals,
)
from pipeline.spherical_gaussians import NEAR_LOBES, near_faces
from pipeline.textured_asset import TexturedAsset
from pipeline.volume_textures import CHANNELS, channel_slices

CLEAR = np.array([40, 44, 52], np.uint8)


def sample_asset(
    subdivisions: int = 0, views: int = 8, width: int = 480, height: int = 360, seed: int = 0
) -> BakedAsset:
    """The sample scene as a baked asset; `views` orbit cameras of `width` x `height` in its
    extras."""
    scene = build_scene(seed)
    vertices, faces, normals = scene.vertices, scene.faces, scene.vertex_normals
    origin = np.arange(len(faces))
    for _ in range(subdivisions):
        vertices, faces, normals = _subdivide(vertices, faces, normals)
        origin = np.repeat(origin, 4)
    material = np.zeros(len(vertices), np.int32)
    material[faces.ravel()] = np.repeat(scene.face_material[origin], 3)
    normals = _unit(
        np.where(
            np.linalg.norm(normals, axis=1, keepdims=True) > 0,
            normals,
            vertex_normals(vertices, faces, np.ones(len(faces), bool)),
        )
    )
    diffuse = _head_on_colour(vertices, normals, material, scene.texture_offsets)
    rng = np.random.default_rng(seed)
    codes = {"diffuse": diffuse, **_lobe_codes(normals, rng)}
    cameras = orbit_cameras(views, width, height, seed)
    return BakedAsset(
        vertices=vertices.astype(np.float32),
        faces=faces.astype(np.uint32),
        near=near_faces(vertices, faces),
        codes=codes,
        clear=CLEAR,
        extras={"cameras": camera_extras(cameras, "orbit"), "source": "sample scene ground truth"},
    )


def camera_extras(cameras: list[Camera], prefix: str) -> list[dict]:
    """Cameras as the viewer reads them from `extras["cameras"]`, named `prefix_000`, ..."""
    return [camera.to_dict(f"{prefix}_{k:03d}") for k, camera in enumerate(cameras)]


def _subdivide(vertices, faces, normals):
    """Every face split in four; trimesh writes face k's four children at 4k .. 4k + 3."""
    new_vertices, new_faces, attributes = trimesh.remesh.subdivide(
        vertices, faces, vertex_attributes={"normal": normals}
    )
    assert len(new_faces) == 4 * len(faces)
    return new_vertices, new_faces, attributes["normal"]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)


def _head_on_colour(vertices, normals, material, offsets) -> np.ndarray:
    """[V, 3] uint8: the procedural texture, lit, seen along the normal, in sRGB."""
    light = np.asarray(LIGHT_DIRECTION, np.float32)
    table = material_table(MATERIALS.values(), offsets)
    samples = [
        vertices.astype(np.float32),
        normals.astype(np.float32),
        (-normals).astype(np.float32),
        np.ones(len(vertices), np.float32),
        material,
    ]
    linear = run_chunked(surface_colour, samples, table, light)
    return encode_srgb(linear)


def _lobe_codes(normals: np.ndarray, rng: np.random.Generator) -> dict:
    count = len(normals)
    means = _unit(
        (0.8 * normals[:, None, :] + rng.normal(0.0, 0.5, (count, NEAR_LOBES, 3))).reshape(-1, 3)
    ).reshape(count, NEAR_LOBES, 3)
    strength = np.array([90.0, 60.0, 40.0])[None, :, None]
    return {
        "mean": np.round((means + 1.0) * 127.5).clip(0, 255).astype(np.uint8),
        "colour": (rng.uniform(0.0, 1.0, (count, NEAR_LOBES, 3)) * strength).astype(np.uint8),
        "sharpness": rng.integers(0, 256, (count, NEAR_LOBES)).astype(np.uint8),
    }


def sample_textured_asset(
    subdivisions: int = 0,
    views: int = 8,
    width: int = 480,
    height: int = 360,
    triplane_resolution: int = 512,
    voxel_resolution: int = 64,
    seed: int = 0,
) -> TexturedAsset:
    """The sample scene's mesh and cameras (`sample_asset`) with seeded random model-B
    textures: planes [3, P, P, C] and voxels [V, V, V, C] uint8 in which every channel varies
    around a centre (the lobe colours low, so that the lobes show without clipping most
    pixels), planes and voxels alike."""
    base = sample_asset(
        subdivisions=subdivisions, views=views, width=width, height=height, seed=seed
    )
    rng = np.random.default_rng([seed, 2])
    P, V = triplane_resolution, voxel_resolution
    centre, spread = _texel_ranges()

    def texels(shape: tuple[int, ...]) -> np.ndarray:
        t = centre + spread * rng.uniform(-1.0, 1.0, (*shape, CHANNELS))
        return np.round(np.clip(t, 0.0, 1.0) * 255.0).astype(np.uint8)

    return TexturedAsset(
        base.vertices, base.faces, texels((3, P, P)), texels((V, V, V)), base.clear, base.extras
    )


def _texel_ranges() -> tuple[np.ndarray, np.ndarray]:
    """Per channel, the centre and half-width [C] of the random texels. Four textures at the
    centre t give u = sigmoid(24 (t - 0.5)): 0.5 for diffuse, mean and sharpness, about 0.1 for
    the lobe colours."""
    slices = channel_slices()
    centre = np.full(CHANNELS, 0.5)
    spread = np.full(CHANNELS, 0.2)
    centre[slices["colour"].ravel()] = 0.41
    spread[slices["colour"].ravel()] = 0.08
    spread[slices["mean"].ravel()] = 0.3
    spread[slices["sharpness"]] = 0.25
    return centre, spread
