"""The bundled sample scene: a procedural, deterministic photo set with its ground truth.

World units are arbitrary ("units"); z is up and the ground's top is the plane z = 0. The scene:
a textured ground disk of radius `GROUND_RADIUS`, textured solids (box, sphere, cylinder, torus,
cone) within about 1.2 units of the origin, and thin structures: vertical rods and a wire fence
whose wires are thinner than a pixel from every camera at 480 x 360. Every part is a closed
triangle mesh; a face's `part` names where it came from and `thin` marks rods and fence.

Cameras (`Camera`, OpenCV convention) sit on an orbit of radius `ORBIT_RADIUS` about the origin
with the elevation swinging smoothly between `ELEVATION_DEG`, all looking at `LOOK_AT`.

Appearance is a function of the world-space hit point only (3D procedural textures: multi-octave
value noise cut into sharp-edged patches, fine speckle, tiles on the ground), lit by one fixed
directional light (Lambert + ambient + a mild Blinn-Phong highlight, hard shadows), so every view
agrees. The background is a sky that depends on the ray direction only. Textures, shading and sky
live in `pipeline.procedural_texture`; this module picks the materials (`MATERIALS`), casts the
rays and shadow rays, and writes the files. Each pixel averages `supersample**2` stratified
sub-rays in linear light, which makes sub-pixel wires partly visible instead of aliased. Colours
are linear RGB in [0, 1] until `encode_srgb` turns them into sRGB bytes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from PIL import Image

from pipeline.cameras import Camera, look_at
from pipeline.colmap_model import write_text_model
from pipeline.errors import InputError
from pipeline.nerf_transforms import write_transforms
from pipeline.procedural_texture import (
    Material,
    dot,
    material_table,
    run_chunked,
    sky_colour,
    surface_colour,
)
from pipeline.raycast import RayCaster
from pipeline.rays import image_uv, pixel_rays, stack_cameras, subpixel_offsets

ORBIT_RADIUS = 3.8
LOOK_AT = (0.0, 0.0, 0.25)
ELEVATION_DEG = (20.0, 45.0)
FOV_X_DEG = 55.0
GROUND_RADIUS = 2.8
LIGHT_DIRECTION = tuple(np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82]))

_SHADOW_OFFSET = 1e-4  # units; well below the thinnest wire's radius (0.0018)

# The scene's materials by name; `SampleScene.face_material` and the texture table use this order.
MATERIALS = {
    "ground": Material("b1a996 c27b4b 6b7789 cdb880", 2.5, 36.0, tile_freq=4.0, specular=0.05),
    "box": Material("db4b3f f6e04b 2a2a30 ededdb", 6.0, 55.0),
    "sphere": Material("3982db 4fd2db f1f4f6 1d2a5f", 5.0, 60.0, specular=0.2),
    "cylinder": Material("4fb03f d2e04b 1d5a28 f6f6cc", 6.5, 50.0),
    "torus": Material("c4299f f6b02a 5b1d81 f6e7ed", 8.0, 60.0, specular=0.2),
    "cone": Material("e69e2a 81482a f1efe6 2aa1a1", 7.0, 55.0),
    "rod": Material("e63b2f ededed e63b2f ededed", 1.0, 1.0, stripe_freq=8.0, specular=0.3),
    "post": Material("9c7240 b98f5a 7a533a c8ab7a", 12.0, 40.0, stripe_freq=10.0),
    "wire": Material("2f2f33 2f2f33 2f2f33 2f2f33", 1.0, 1.0, specular=0.4, shininess=60.0),
}
_MATERIAL_IDS = {name: k for k, name in enumerate(MATERIALS)}


@dataclass(frozen=True)
class ScenePart:
    """One closed mesh of the scene: faces [start, stop) of the scene's face list."""

    name: str
    material: str
    thin: bool
    radius: float | None  # the tube radius of a rod or wire, units; None for the rest
    start: int
    stop: int


@dataclass(frozen=True)
class SampleScene:
    """The scene as arrays; F faces, V vertices, M materials."""

    vertices: np.ndarray  # [V, 3] float64
    faces: np.ndarray  # [F, 3] int64
    vertex_normals: np.ndarray  # [V, 3] float64, from the smooth faces around each vertex
    face_normals: np.ndarray  # [F, 3] float64, outward unit normals
    face_smooth: np.ndarray  # [F] bool: shade with interpolated vertex normals
    face_material: np.ndarray  # [F] int32 index into MATERIALS
    face_thin: np.ndarray  # [F] bool: part of a thin structure (rod or fence)
    parts: tuple[ScenePart, ...]
    texture_offsets: np.ndarray  # [M, 3] float32 noise-space shift per material (the seed)
    seed: int

    @property
    def thin_faces(self) -> np.ndarray:
        """[T] int64 indices of the faces of thin structures."""
        return np.flatnonzero(self.face_thin).astype(np.int64)

    @property
    def bounds(self) -> np.ndarray:
        """[2, 3] axis-aligned bounding box (min, max) of all geometry."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])


@dataclass(frozen=True)
class SampleSummary:
    """What `write_sample` wrote."""

    out_dir: Path
    cameras: list[Camera]
    image_paths: list[Path]
    faces: int
    thin_faces: int
    seconds: float


@dataclass(frozen=True)
class _Piece:
    name: str
    mesh: trimesh.Trimesh
    smooth: np.ndarray  # [F] bool
    material: str
    thin: bool = False
    radius: float | None = None


# -- geometry -----------------------------------------------------------------------------------


def build_scene(seed: int = 0) -> SampleScene:
    """The sample scene; `seed` jitters the layout and shifts the textures."""
    rng = np.random.default_rng(seed)
    pieces = [_ground(), *_solids(rng), *_rods(rng), *_fence()]
    offsets = rng.uniform(0.0, 100.0, (len(MATERIALS), 3)).astype(np.float32)
    return _assemble(pieces, offsets, seed)


def _ground() -> _Piece:
    # A slab rather than a disk so that the ground is a closed mesh too; its top is z = 0.
    mesh = trimesh.creation.cylinder(radius=GROUND_RADIUS, height=0.1, sections=128)
    mesh.apply_translation([0.0, 0.0, -0.05])
    # The caps are fans of long slivers that overlap in Embree's BVH; small faces cast faster.
    mesh = mesh.subdivide_to_size(0.3)
    return _Piece("ground", mesh, np.zeros(len(mesh.faces), bool), "ground")


def _solids(rng: np.random.Generator) -> list[_Piece]:
    """Box, sphere, cylinder, torus and cone, each sunk 1 cm into the ground."""
    jitter = rng.uniform(-0.05, 0.05, (5, 2))
    box = trimesh.creation.box(extents=[0.42, 0.42, 0.42])
    box.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, np.pi), [0, 0, 1]))
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    cylinder = trimesh.creation.cylinder(radius=0.16, height=0.65, sections=96)
    torus = trimesh.creation.torus(0.22, 0.07, major_sections=96, minor_sections=32)
    cone = trimesh.creation.cone(radius=0.2, height=0.55, sections=96)
    placed = [
        ("box", box, (0.55, 0.35, 0.20), np.zeros(len(box.faces), bool)),
        ("sphere", sphere, (-0.55, 0.40, 0.28), _all(sphere)),
        ("cylinder", cylinder, (0.12, 0.80, 0.315), _sides(cylinder, [0, 0, 1])),
        ("torus", torus, (-0.42, -0.35, 0.06), _all(torus)),
        ("cone", cone, (0.0, 0.05, -0.01), cone.face_normals[:, 2] > -0.99),  # not the base
    ]
    pieces = []
    for (name, mesh, (x, y, z), smooth), (dx, dy) in zip(placed, jitter, strict=True):
        mesh.apply_translation([x + dx, y + dy, z])
        pieces.append(_Piece(name, mesh, smooth, name))
    return pieces


def _all(mesh: trimesh.Trimesh) -> np.ndarray:
    return np.ones(len(mesh.faces), bool)


def _sides(mesh: trimesh.Trimesh, axis) -> np.ndarray:
    """Faces of a tube's mantle (smooth), as opposed to its flat end caps."""
    return np.abs(mesh.face_normals @ np.asarray(axis, float)) < 0.5


def _tube(p0, p1, radius: float, sections: int) -> tuple[trimesh.Trimesh, np.ndarray]:
    mesh = trimesh.creation.cylinder(radius=radius, segment=[p0, p1], sections=sections)
    return mesh, _sides(mesh, np.subtract(p1, p0) / np.linalg.norm(np.subtract(p1, p0)))


def _rods(rng: np.random.Generator) -> list[_Piece]:
    """Vertical rods from about two pixels wide down to below one pixel."""
    specs = [
        ((0.62, -0.28), 0.010, 0.95),
        ((-0.92, -0.08), 0.006, 0.85),
        ((0.93, -0.02), 0.004, 0.75),
        ((-0.22, 0.98), 0.005, 0.70),
    ]
    pieces = []
    for k, ((x, y), radius, height) in enumerate(specs):
        x, y = np.array([x, y]) + rng.uniform(-0.04, 0.04, 2)
        mesh, smooth = _tube([x, y, -0.01], [x, y, height], radius, 8)
        pieces.append(_Piece(f"rod_{k}", mesh, smooth, "rod", thin=True, radius=radius))
    return pieces


def _fence() -> list[_Piece]:
    """Five square posts along y = -0.9 strung with horizontal and crossed diagonal wires."""
    xs, y, top = np.linspace(-0.8, 0.8, 5), -0.9, 0.45
    pieces = []
    for k, x in enumerate(xs):
        post = trimesh.creation.box(extents=[0.03, 0.03, top + 0.01])
        post.apply_translation([x, y, top / 2 - 0.005])
        pieces.append(_Piece(f"post_{k}", post, np.zeros(12, bool), "post", thin=True))
    for k, (z, radius) in enumerate([(0.1, 0.0035), (0.2, 0.0025), (0.3, 0.003), (0.4, 0.002)]):
        mesh, smooth = _tube([xs[0], y, z], [xs[-1], y, z], radius, 6)
        pieces.append(_Piece(f"wire_h{k}", mesh, smooth, "wire", thin=True, radius=radius))
    for k, (x0, x1) in enumerate(zip(xs[:-1], xs[1:], strict=True)):
        for j, (z0, z1) in enumerate([(0.05, 0.4), (0.4, 0.05)]):
            mesh, smooth = _tube([x0, y, z0], [x1, y, z1], 0.0018, 6)
            name = f"wire_d{2 * k + j}"
            pieces.append(_Piece(name, mesh, smooth, "wire", thin=True, radius=0.0018))
    return pieces


def _assemble(pieces: list[_Piece], offsets: np.ndarray, seed: int) -> SampleScene:
    vertices, faces, normals, parts = [], [], [], []
    base = start = 0
    for piece in pieces:
        mesh = piece.mesh
        vertices.append(mesh.vertices)
        faces.append(mesh.faces + base)
        normals.append(vertex_normals(mesh.vertices, mesh.faces, piece.smooth))
        stop = start + len(mesh.faces)
        parts.append(ScenePart(piece.name, piece.material, piece.thin, piece.radius, start, stop))
        base, start = base + len(mesh.vertices), stop
    v, f = np.concatenate(vertices), np.concatenate(faces).astype(np.int64)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    sizes = [p.stop - p.start for p in parts]
    return SampleScene(
        vertices=v,
        faces=f,
        vertex_normals=np.concatenate(normals),
        face_normals=cross / np.linalg.norm(cross, axis=1, keepdims=True),
        face_smooth=np.concatenate([p.smooth for p in pieces]),
        face_material=np.repeat([_MATERIAL_IDS[p.material] for p in pieces], sizes).astype(
            np.int32
        ),
        face_thin=np.repeat([p.thin for p in pieces], sizes),
        parts=tuple(parts),
        texture_offsets=offsets,
        seed=seed,
    )


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, smooth: np.ndarray) -> np.ndarray:
    """[V, 3] area-weighted mean normal of the smooth faces at each vertex (0 where none)."""
    cross = np.cross(
        vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    )
    sums = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(sums, faces[smooth, k], cross[smooth])
    length = np.linalg.norm(sums, axis=1, keepdims=True)
    return np.divide(sums, length, out=np.zeros_like(sums), where=length > 0)


# -- cameras ------------------------------------------------------------------------------------


def orbit_cameras(views: int, width: int, height: int, seed: int = 0) -> list[Camera]:
    """`views` cameras evenly spaced in azimuth on the orbit, elevation a sinusoid in azimuth.

    The elevation swings twice per turn between `ELEVATION_DEG`, so the centres are not
    coplanar; `seed` rotates where the orbit starts and where the swing peaks.
    """
    rng = np.random.default_rng([seed, 1])
    azimuth0, swing0 = rng.uniform(0.0, 2.0 * np.pi, 2)
    focal = 0.5 * width / np.tan(0.5 * np.radians(FOV_X_DEG))
    low, high = ELEVATION_DEG
    cameras = []
    for k in range(views):
        azimuth = azimuth0 + 2.0 * np.pi * k / views
        swing = np.sin(2 * azimuth + swing0)
        elevation = np.radians(0.5 * (low + high) + 0.5 * (high - low) * swing)
        ground = np.cos(elevation)
        eye = ORBIT_RADIUS * np.array(
            [ground * np.cos(azimuth), ground * np.sin(azimuth), np.sin(elevation)]
        )
        c2w = look_at(eye, np.array(LOOK_AT))
        cameras.append(Camera(focal, focal, width / 2, height / 2, width, height, c2w))
    return cameras


# -- rendering ----------------------------------------------------------------------------------


def render_view(
    scene: SampleScene, caster: RayCaster, camera: Camera, supersample: int = 3
) -> np.ndarray:
    """[H, W, 3] uint8 sRGB image: the box-filtered mean of supersample**2 sub-rays a pixel."""
    subrays = supersample * supersample
    uv = image_uv(camera.width, camera.height, subpixel_offsets(subrays)).reshape(-1, 2)
    intrinsics, c2w = stack_cameras([camera])
    dirs = run_chunked(
        _ray_directions,
        [uv.astype(np.float32)],
        intrinsics[0].astype(np.float32),
        c2w[0].astype(np.float32),
    )
    hits = caster.cast(np.broadcast_to(camera.centre, dirs.shape), dirs)
    hit = hits.hit
    radiance = np.empty_like(dirs)
    radiance[~hit] = run_chunked(sky_colour, [dirs[~hit]])
    radiance[hit] = _surface_radiance(
        scene, caster, dirs[hit], hits.face_id[hit], hits.barycentric[hit]
    )
    pixels = np.einsum("nsc->nc", radiance.reshape(-1, subrays, 3)) / subrays
    return encode_srgb(pixels.reshape(camera.height, camera.width, 3))


@jax.jit
def _ray_directions(uv, intrinsics, c2w):
    """[N, 3] unit directions through pixel positions uv [N, 2] (the one ray generator)."""
    return pixel_rays(intrinsics, c2w, uv, xp=jnp)[1]


def _surface_radiance(scene: SampleScene, caster: RayCaster, dirs, face, bary) -> np.ndarray:
    """[N, 3] radiance of samples that hit faces `face` [N] at `bary` [N, 3] along `dirs`."""
    light = np.asarray(LIGHT_DIRECTION, dtype=np.float32)
    mesh = [
        scene.vertices.astype(np.float32),
        scene.faces.astype(np.int32),
        scene.vertex_normals.astype(np.float32),
        scene.face_normals.astype(np.float32),
        scene.face_smooth,
        light,
    ]
    geometry = run_chunked(_surface_geometry, [face, bary, dirs], *mesh)
    points, normals = geometry[:, :3], geometry[:, 3:6]
    facing_light = geometry[:, 9] > 0
    lit = np.zeros(len(face), np.float32)
    lit[facing_light] = ~caster.occluded(geometry[facing_light, 6:9], light)
    table = material_table(MATERIALS.values(), scene.texture_offsets)
    samples = [points, normals, dirs, lit, scene.face_material[face]]
    return run_chunked(surface_colour, samples, table, light)


@jax.jit
def _surface_geometry(
    face, bary, dirs, vertices, faces, vertex_normals, face_normals, smooth, light
):
    """[N, 10] per hit: point, shading normal, shadow-ray origin, and 1 if the face turns to
    the light (else 0); normals face the ray."""
    corners = faces[face].T  # [3, N] vertex ids
    w = bary.T
    points = sum(w[k] * vertices.T[:, corners[k]] for k in range(3))
    interpolated = sum(w[k] * vertex_normals.T[:, corners[k]] for k in range(3))
    interpolated = interpolated / jnp.sqrt(jnp.maximum(dot(interpolated, interpolated), 1e-24))
    geometric = face_normals.T[:, face]
    # A ray can meet a face from behind only from inside a solid; flip so lighting stays sane.
    side = jnp.where(dot(geometric, dirs.T) > 0, -1.0, 1.0)
    geometric = side * geometric
    normals = jnp.where(smooth[face], side * interpolated, geometric)
    # Shadow rays start just off the surface, on its outer side, so they do not hit it again.
    origins = points + _SHADOW_OFFSET * geometric
    facing = (dot(geometric, light) > 0).astype(jnp.float32)
    return jnp.concatenate([points, normals, origins, facing[None]]).T


def encode_srgb(linear: np.ndarray) -> np.ndarray:
    """Linear RGB [..., 3] in [0, 1] -> sRGB uint8 (a plain 2.2 gamma)."""
    return np.round(255.0 * np.clip(linear, 0.0, 1.0) ** (1 / 2.2)).astype(np.uint8)


# -- writing ------------------------------------------------------------------------------------


def write_sample(
    out_dir: Path,
    *,
    seed: int = 0,
    views: int = 48,
    width: int = 480,
    height: int = 360,
    supersample: int = 3,
    progress: Callable[[int, int], None] | None = None,
) -> SampleSummary:
    """Render the sample scene into `out_dir` with its ground truth.

    Writes `images/view_NNN.jpg`, `transforms.json`, `sparse/0/` (COLMAP text model of the
    true cameras), `mesh.ply` (all faces, with per-face `thin` and `part` properties),
    `thin_faces.npy` (int64 face indices) and `scene.json`. `progress(done, total)` is called
    after each view. The same arguments give byte-identical files.
    """
    _check_arguments(views, width, height, supersample)
    started = time.perf_counter()
    out_dir = Path(out_dir)
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    scene = build_scene(seed)
    cameras = orbit_cameras(views, width, height, seed)
    names = [f"view_{k:03d}.jpg" for k in range(views)]
    caster = RayCaster(scene.vertices, scene.faces)
    render = partial(render_view, scene, caster, supersample=supersample)
    # Two views in flight overlap one view's single-threaded numpy with the other's ray casts.
    with ThreadPoolExecutor(2) as pool:
        images = pool.map(render, cameras)
        for done, (name, image) in enumerate(zip(names, images, strict=True), start=1):
            Image.fromarray(image).save(out_dir / "images" / name, quality=95, subsampling=0)
            if progress is not None:
                progress(done, views)
    write_transforms(out_dir / "transforms.json", cameras, [f"images/{n}" for n in names])
    write_text_model(out_dir / "sparse" / "0", cameras, names)
    _write_mesh(out_dir / "mesh.ply", scene)
    np.save(out_dir / "thin_faces.npy", scene.thin_faces)
    _write_scene_json(out_dir / "scene.json", scene, cameras, supersample)
    return SampleSummary(
        out_dir,
        cameras,
        [out_dir / "images" / n for n in names],
        len(scene.faces),
        len(scene.thin_faces),
        time.perf_counter() - started,
    )


def _check_arguments(views: int, width: int, height: int, supersample: int) -> None:
    if views < 1:
        raise InputError(f"the sample needs at least one view, got views={views}")
    if width < 8 or height < 8:
        raise InputError(f"image size {width}x{height} is too small; use at least 8x8")
    if supersample < 1:
        raise InputError(
            f"supersample must be at least 1 (sub-rays per pixel side), got {supersample}"
        )


def _write_mesh(path: Path, scene: SampleScene) -> None:
    mesh = trimesh.Trimesh(scene.vertices, scene.faces, process=False)
    mesh.face_attributes["thin"] = scene.face_thin.astype(np.uint8)
    part = np.zeros(len(scene.faces), np.uint8)
    for k, p in enumerate(scene.parts):
        part[p.start : p.stop] = k
    mesh.face_attributes["part"] = part
    path.write_bytes(mesh.export(file_type="ply", encoding="binary", include_attributes=True))


def _object_bounds(scene: SampleScene) -> np.ndarray:
    """[2, 3] bounding box of everything but the ground (what a field must resolve finely)."""
    keep = np.ones(len(scene.faces), bool)
    for part in scene.parts:
        keep[part.start : part.stop] = part.name != "ground"
    ids = np.unique(scene.faces[keep])
    return np.stack([scene.vertices[ids].min(axis=0), scene.vertices[ids].max(axis=0)])


def _write_scene_json(path: Path, scene: SampleScene, cameras: list[Camera], supersample: int):
    first = cameras[0]
    meta = {
        "description": (
            "Kiln sample scene: textured box, sphere, cylinder, torus and cone on a textured "
            "ground disk, with thin rods and a wire fence (wires thinner than a pixel), "
            "a fixed sun and a sky; cameras on an orbit. Units are arbitrary, z is up, "
            "the ground's top is z = 0; cameras are OpenCV camera-to-world."
        ),
        "seed": scene.seed,
        "views": len(cameras),
        "width": first.width,
        "height": first.height,
        "supersample": supersample,
        "fov_x_deg": FOV_X_DEG,
        "orbit_radius": ORBIT_RADIUS,
        "elevation_deg": list(ELEVATION_DEG),
        "look_at": list(LOOK_AT),
        "light_direction": list(LIGHT_DIRECTION),
        "ground_radius": GROUND_RADIUS,
        "bounds": scene.bounds.tolist(),
        "object_bounds": _object_bounds(scene).tolist(),
        "vertices": len(scene.vertices),
        "faces": len(scene.faces),
        "thin_faces": len(scene.thin_faces),
        "parts": [
            {
                "name": p.name,
                "material": p.material,
                "thin": p.thin,
                "radius": p.radius,
                "faces": [p.start, p.stop],
            }
            for p in scene.parts
        ],
    }
    path.write_text(json.dumps(meta, indent=2))
