"""glTF 2.0 export of a `BakedAsset` (the BakedSDF per-vertex spherical-Gaussian mesh, format
"bakedsdf-sg") or a `TexturedAsset` (BOG's triplane + voxel textures, format "bog-triplane-sg")
and its decoder. This is the file users download: `scene.glb`, and `scene.glb.gz` to serve.
`encode_glb` dispatches on the asset's type, `decode_glb` on `asset.extras.kiln.format`.

Layout "bakedsdf-sg" (a binary glTF, GLB: a 12-byte header, one JSON chunk, one BIN chunk;
little-endian):

- One buffer (the BIN chunk), one scene (the default, `scene: 0`) with one node holding one
  mesh. Positions are in the scene's normalised coordinates; the transform to world
  coordinates, where known, is in the extras (below), not on the node.
- The mesh has up to two primitives, as in the glb files the BakedSDF authors released: first
  the near primitive (faces with `near` True, `NEAR_LOBES` = 3 lobes per vertex), then the far
  one (the other faces, `FAR_LOBES` = 1 lobe). A primitive with no faces is left out; an asset
  with no faces at all cannot be written.
- Each primitive has its own vertices: those its faces use, numbered in order of first use
  (faces read row by row). A vertex used by both kinds of face appears in both primitives;
  a vertex no face uses is not written.
- `mode` 4 (TRIANGLES); `indices` uint32 SCALAR, 3 per face, in a bufferView with target
  ELEMENT_ARRAY_BUFFER.
- Vertex attributes, each in a bufferView of its own (target ARRAY_BUFFER), so that every
  stream is homogeneous and gzips well:

      POSITION       float32 VEC3, tightly packed (12 bytes a vertex), with accessor min/max
      COLOR_0        uint8 normalised VEC3, byteStride 4: the diffuse code
      _sg_mean_i     uint8 normalised VEC3, byteStride 4: lobe i's mean code
      _sg_color_i    uint8 normalised VEC3, byteStride 4: lobe i's colour code
      _sg_scale_i    uint8 normalised SCALAR, byteStride 4: lobe i's sharpness code

  with i = 0, 1, 2 on the near primitive and i = 0 on the far one. glTF wants every vertex
  attribute element 4-byte aligned (accessor byteOffset and bufferView byteStride multiples of
  4), hence the stride of 4 for 3- and 1-byte elements; the padding bytes are 0. COLOR_0 is
  VEC3, not VEC4 with an alpha of 255: the diffuse code has no alpha, and a VEC4 would take
  the same 4 bytes.
- A code `u` in 0..255 reads on the GPU as u / 255 (uint8 normalised) and decodes as
  `kiln.decodings` says (pipeline/spherical_gaussians.py): diffuse and sg_color `u`, sg_mean
  `normalize(2 u - 1)`, sg_scale (the sharpness) log-uniform in `kiln.sharpness_range`.
  The view-dependent colour is  diffuse + sum_i sg_color_i exp(sharpness_i (mean_i . d - 1)),
  clipped to [0, 1], for the unit view direction d (camera to surface).
- No material: the viewer's shader reads the attributes above. Generic viewers show the
  mesh with its diffuse colour (COLOR_0).
- `asset`: version "2.0", generator "Kiln", and `asset.extras`: the `BakedAsset.extras`
  (JSON, as given), plus the reserved key `kiln`:

      {"format": "bakedsdf-sg", "lobes": {"near": 3, "far": 1},
       "decodings": {...}, "sharpness_range": [min, max],
       "clear_color": [r, g, b] (uint8, the colour of pixels that hit nothing),
       "bounds": {"min": [x, y, z], "max": [x, y, z]} (of the written vertices)}

Layout "bog-triplane-sg" (the same container, scene, node and mesh; pipeline/volume_textures.py
defines the terms):

- One primitive, `mode` 4: POSITION float32 VEC3 (every vertex of the asset, in its order,
  with min/max), COLOR_0 uint8 normalised VEC3 with byteStride 4 (the decoded diffuse colour
  at each vertex, round(255 u), for generic viewers; the shader does not need it), `indices`
  uint32 (the asset's faces, in order).
- Nine PNG images (RGBA, 8 bits a channel, no colour chunks) in bufferViews of their own
  (no target, `mimeType` image/png), each the `source` of one texture, all with the one
  sampler: magFilter and minFilter LINEAR (9729), wrapS and wrapT CLAMP_TO_EDGE (33071).
  Textures 0, 1, 2 are the xy, xz, yz planes; textures 3 + g (g = 0..5) the voxel grid's RGBA
  group g. Channel c of the 24 lives in group c // 4, component c % 4 (`kiln.groups`).
- An *atlas* is N x N tiles in one image, `rows` tiles high and `columns` wide, tile k at
  column k // rows and row k % rows (pixels x in [column N, column N + N), y in
  [row N, row N + N), y = 0 the image's top row); rows = min(tiles, floor(16384 / N)), so
  for every resolution the configs allow below that a single column, which is what WebGL2's
  texImage3D takes for a 2D-array or 3D texture as it stands. A plane's atlas holds its 6
  groups (tile g = group g); texel [j, i] of a tile is texture coordinate
  ((i + 0.5) / P, (j + 0.5) / P) along the plane's two axes (`kiln.planes.axes`; upload
  without UNPACK_FLIP_Y). A voxel group's atlas holds its V z-slices (tile k = z index k),
  texel [j, i] the x index i, y index j. Unused tiles are 0.
- `asset.extras.kiln` is the manifest the viewer rebuilds and decodes the textures from:

      {"format": "bog-triplane-sg", "channels": [24 names], "groups": [6 x 4 names],
       "lobes": 3, "feature_scale": 3.0, "feature": ..., "code": ..., "decodings": {...},
       "sharpness_range": [min, max], "shading": ..., "contraction": ..., "sampling": ...,
       "images": ..., "planes": {"resolution": P, "names": ["xy", "xz", "yz"],
       "axes": [[0, 1], [0, 2], [1, 2]], "textures": [0, 1, 2], "atlas": {...}},
       "voxels": {"resolution": V, "textures": [3, ..., 8], "atlas": {...}},
       "clear_color": [r, g, b], "bounds": {"min": [...], "max": [...]}}

  with each atlas {"tile": N, "tiles": count, "rows": r, "columns": c, "width": c N,
  "height": r N}. A fragment at interpolated position x (normalised coordinates) samples the
  four textures of each group at z = contract(x) and decodes
  f = feature_scale (2 (t_xy + t_xz + t_yz + t_voxels) - 4), u = sigmoid(f), then u as in
  "bakedsdf-sg" with all 3 lobes.

`decode_glb` reads a "bog-triplane-sg" file back into a `TexturedAsset` equal to the one
written (COLOR_0 is derived, not read). It reads a "bakedsdf-sg" file back into a `BakedAsset`:
the primitives' vertices one after the
other (near, then far), so a vertex shared by both comes back twice; the faces likewise, near
faces first, each kind in the order it was written, re-indexed to match; `near` from the
primitive a face came from; lobes 1.. of far-primitive vertices set to 0. It reads accessors
by their componentType, type, byteOffset and byteStride, so the same attributes interleaved, or
COLOR_0 as a VEC4, read back too.
"""

from __future__ import annotations

import gzip
import io
import json
import math
import struct
import warnings
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.baked_asset import BakedAsset
from pipeline.spherical_gaussians import (
    DECODINGS,
    FAR_LOBES,
    NEAR_LOBES,
    SHARPNESS_MAX,
    SHARPNESS_MIN,
)
from pipeline.textured_asset import TexturedAsset
from pipeline.volume_textures import (
    CHANNEL_NAMES,
    CHANNELS,
    FEATURE_SCALE,
    GROUPS,
    LOBES,
    PLANE_AXES,
    PLANE_NAMES,
    vertex_diffuse,
)

FORMAT = "bakedsdf-sg"
TEXTURED_FORMAT = "bog-triplane-sg"
GENERATOR = "Kiln"
MAX_ATLAS_SIDE = 16384  # pixels: an atlas is at most this many tiles' worth high

_MAGIC, _VERSION = b"glTF", 2
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TRIANGLES = 4
_FLOAT, _UNSIGNED_BYTE, _UNSIGNED_INT = 5126, 5121, 5125
_LINEAR, _CLAMP_TO_EDGE = 9729, 33071
_PNG = "image/png"
_COMPONENT_DTYPES = {
    5120: np.dtype("i1"),
    5121: np.dtype("u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
_TYPE_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_VEC_TYPES = {1: "SCALAR", 3: "VEC3"}
# Per lobe: glTF attribute prefix -> BakedAsset code key.
_LOBE_ATTRIBUTES = {"_sg_mean_": "mean", "_sg_color_": "colour", "_sg_scale_": "sharpness"}


def encode_glb(asset: BakedAsset | TexturedAsset) -> bytes:
    """The asset as GLB bytes, in its layout of the module docstring. Pure and deterministic."""
    vertices, faces = _checked_mesh(asset)
    if isinstance(asset, TexturedAsset):
        return _encode_textured(asset, vertices, faces)
    near = np.asarray(asset.near, dtype=bool)
    builder = _BinaryBuilder()
    primitives, used_all = [], []
    for lobes, mask in ((NEAR_LOBES, near), (FAR_LOBES, ~near)):
        if mask.any():
            used, local = _vertex_subset(faces[mask])
            primitives.append(_primitive(builder, vertices[used], local, asset.codes, used, lobes))
            used_all.append(used)
    written = vertices[np.concatenate(used_all)]
    gltf = {
        "asset": {"version": "2.0", "generator": GENERATOR, "extras": _extras(asset, written)},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "kiln"}],
        "meshes": [{"name": "kiln", "primitives": primitives}],
        "accessors": builder.accessors,
        "bufferViews": builder.views,
        "buffers": [{"byteLength": builder.length}],
    }
    return _glb(gltf, builder.payload())


def decode_glb(data: bytes) -> BakedAsset | TexturedAsset:
    """A `BakedAsset` or `TexturedAsset` (by `asset.extras.kiln.format`) from GLB bytes written
    by `encode_glb` (or in the same layout).
    Raises ValueError when `data` is not a GLB, or not in either layout."""
    gltf, binary = _read_glb(data)
    textured = _file_format(gltf) == TEXTURED_FORMAT
    decoder, name = (_decode_textured, TEXTURED_FORMAT) if textured else (_decode_layout, FORMAT)
    try:
        return decoder(gltf, binary)
    except (KeyError, IndexError, TypeError, AttributeError) as error:
        # Malformed JSON (a missing key, a string where an object belongs) ends up here.
        raise ValueError(f"GLB is not in Kiln's {name!r} layout: {error!r}") from error


def _checked_mesh(asset: BakedAsset | TexturedAsset) -> tuple[np.ndarray, np.ndarray]:
    """The asset's vertices as float32 and faces as int64, after the checks both layouts
    share."""
    if not len(asset.faces):
        raise ValueError("cannot export an asset with no faces")
    if "kiln" in asset.extras:
        raise ValueError("asset.extras must not hold 'kiln': the file's own facts go there")
    vertices = np.asarray(asset.vertices, dtype="<f4")
    faces = np.asarray(asset.faces, dtype=np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"faces index outside the {len(vertices)} vertices")
    return vertices, faces


def _file_format(gltf: dict):
    """`asset.extras.kiln.format`, or None where the file has none."""
    asset = gltf.get("asset")
    extras = asset.get("extras") if isinstance(asset, dict) else None
    kiln = extras.get("kiln") if isinstance(extras, dict) else None
    return kiln.get("format") if isinstance(kiln, dict) else None


def _decode_layout(gltf: dict, binary: bytes) -> BakedAsset:
    kiln = _kiln_extras(gltf)
    meshes = gltf.get("meshes", [])
    if len(meshes) != 1 or not meshes[0].get("primitives"):
        raise ValueError(f"expected one mesh with primitives, found {len(meshes)} meshes")
    parts = [_read_primitive(gltf, binary, p) for p in meshes[0]["primitives"]]
    lobe_counts = [part["lobes"] for part in parts]
    if sorted(lobe_counts, reverse=True) != lobe_counts or len(set(lobe_counts)) != len(parts):
        raise ValueError(f"expected a near and/or a far primitive, found lobes {lobe_counts}")
    offsets = np.cumsum([0] + [len(part["vertices"]) for part in parts[:-1]])
    codes = {
        key: np.concatenate([part["codes"][key] for part in parts]) for key in parts[0]["codes"]
    }
    faces = [part["faces"] + offset for part, offset in zip(parts, offsets, strict=True)]
    extras = {key: value for key, value in gltf["asset"]["extras"].items() if key != "kiln"}
    return BakedAsset(
        vertices=np.concatenate([part["vertices"] for part in parts]),
        faces=np.concatenate(faces).astype(np.uint32),
        near=np.concatenate([np.full(len(p["faces"]), p["lobes"] == NEAR_LOBES) for p in parts]),
        codes=codes,
        clear=_clear_color(kiln),
        extras=extras,
    )


def gzip_bytes(data: bytes) -> bytes:
    """gzip at the highest level, with mtime 0 and no file name: the same bytes every time."""
    return gzip.compress(data, compresslevel=9, mtime=0)


def write_scene(folder: Path, asset: BakedAsset | TexturedAsset) -> dict:
    """Writes `folder/scene.glb` and `folder/scene.glb.gz`; returns {file name: size in bytes}."""
    glb = encode_glb(asset)
    packed = gzip_bytes(glb)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sizes = {}
    for name, payload in (("scene.glb", glb), ("scene.glb.gz", packed)):
        (folder / name).write_bytes(payload)
        sizes[name] = len(payload)
    return sizes


def _vertex_subset(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertex ids [U] that `faces` [F, 3] use, in order of first use, and `faces` re-indexed
    into them [F, 3] uint32."""
    flat = faces.reshape(-1)
    ids, first = np.unique(flat, return_index=True)
    used = ids[np.argsort(first, kind="stable")]
    lookup = np.empty(int(flat.max()) + 1, dtype=np.uint32)
    lookup[used] = np.arange(len(used), dtype=np.uint32)
    return used, lookup[faces]


def _primitive(builder, vertices, faces, codes: dict, used, lobes: int) -> dict:
    """One primitive's JSON, its arrays appended to `builder`."""
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    attributes = {
        "POSITION": builder.add(
            vertices, _FLOAT, "VEC3", _ARRAY_BUFFER, min=_floats(low), max=_floats(high)
        ),
        "COLOR_0": builder.add_codes(codes["diffuse"][used]),
    }
    for lobe in range(lobes):
        for prefix, key in _LOBE_ATTRIBUTES.items():
            attributes[f"{prefix}{lobe}"] = builder.add_codes(codes[key][used, lobe])
    indices = builder.add(faces.reshape(-1, 1), _UNSIGNED_INT, "SCALAR", _ELEMENT_ARRAY_BUFFER)
    return {"attributes": attributes, "indices": indices, "mode": _TRIANGLES}


class _BinaryBuilder:
    """Collects the BIN chunk, its bufferViews and accessors, one bufferView per accessor."""

    def __init__(self) -> None:
        self.accessors: list[dict] = []
        self.views: list[dict] = []
        self._chunks: list[bytes] = []
        self.length = 0

    def add(self, array, component, type_, target, stride=None, normalized=False, **bounds):
        """Appends `array` [N, k] (already in its stored dtype and, for strided views, padded
        to the stride); returns the accessor's index."""
        raw = np.ascontiguousarray(array).tobytes()
        view = self.add_view(raw, target=target)
        if stride is not None:
            self.views[view]["byteStride"] = stride
        accessor = {"bufferView": view, "componentType": component}
        if normalized:
            accessor["normalized"] = True
        accessor.update({"count": len(array), "type": type_, **bounds})
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def add_view(self, raw: bytes, **properties) -> int:
        """Appends `raw` (padded to 4 bytes) as a bufferView of its own; returns its index."""
        view = {"buffer": 0, "byteOffset": self.length, "byteLength": len(raw), **properties}
        self._chunks.append(raw + b"\0" * (-len(raw) % 4))
        self.length += len(self._chunks[-1])
        self.views.append(view)
        return len(self.views) - 1

    def add_codes(self, codes: np.ndarray) -> int:
        """uint8 codes [N] or [N, 3] as a normalised attribute, each element padded to 4 bytes."""
        codes = codes.reshape(len(codes), -1)
        padded = np.zeros((len(codes), 4), dtype=np.uint8)
        padded[:, : codes.shape[1]] = codes
        type_ = _VEC_TYPES[codes.shape[1]]
        return self.add(padded, _UNSIGNED_BYTE, type_, _ARRAY_BUFFER, stride=4, normalized=True)

    def payload(self) -> bytes:
        return b"".join(self._chunks)


def _floats(values: np.ndarray) -> list[float]:
    # float32 -> float is exact, so the validator's check of min/max against the data holds.
    return [float(v) for v in values]


def _extras(asset: BakedAsset, written: np.ndarray) -> dict:
    clear = np.asarray(asset.clear)
    if clear.shape != (3,):
        raise ValueError(f"clear must be 3 uint8 values, got shape {clear.shape}")
    kiln = {
        "format": FORMAT,
        "lobes": {"near": NEAR_LOBES, "far": FAR_LOBES},
        "decodings": dict(DECODINGS),
        "sharpness_range": [SHARPNESS_MIN, SHARPNESS_MAX],
        "clear_color": [int(c) for c in clear.astype(np.uint8)],
        "bounds": {"min": _floats(written.min(axis=0)), "max": _floats(written.max(axis=0))},
    }
    return {**asset.extras, "kiln": kiln}


def _glb(gltf: dict, binary: bytes) -> bytes:
    """The GLB container: header, JSON chunk padded with spaces, BIN chunk padded with zeros."""
    text = json.dumps(gltf, separators=(",", ":"), allow_nan=False).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join(
        [
            struct.pack("<4sII", _MAGIC, _VERSION, total),
            struct.pack("<II", len(text), _CHUNK_JSON),
            text,
            struct.pack("<II", len(binary), _CHUNK_BIN),
            binary,
        ]
    )


def _read_glb(data: bytes) -> tuple[dict, bytes]:
    """The JSON (parsed) and BIN chunk of GLB bytes."""
    if len(data) < 20 or data[:4] != _MAGIC:
        raise ValueError("not a GLB file: no 'glTF' magic")
    _, version, total = struct.unpack_from("<4sII", data)
    if version != _VERSION:
        raise ValueError(f"GLB version {version}, expected {_VERSION}")
    if total > len(data):
        raise ValueError(f"GLB header says {total} bytes, file has {len(data)}")
    chunks, offset = [], 12
    while offset + 8 <= total:
        length, kind = struct.unpack_from("<II", data, offset)
        if offset + 8 + length > total:
            raise ValueError("GLB chunk runs past the end of the file")
        chunks.append((kind, data[offset + 8 : offset + 8 + length]))
        offset += 8 + length
    if not chunks or chunks[0][0] != _CHUNK_JSON:
        raise ValueError("GLB has no JSON chunk first")
    try:
        gltf = json.loads(chunks[0][1])
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"GLB JSON chunk is not valid JSON: {error}") from error
    if not isinstance(gltf, dict):
        raise ValueError("GLB JSON chunk is not an object")
    binary = chunks[1][1] if len(chunks) > 1 and chunks[1][0] == _CHUNK_BIN else b""
    return gltf, binary


def _kiln_extras(gltf: dict) -> dict:
    extras = gltf.get("asset", {}).get("extras")
    kiln = extras.get("kiln") if isinstance(extras, dict) else None
    if not isinstance(kiln, dict) or kiln.get("format") != FORMAT:
        raise ValueError(f"not a Kiln {FORMAT!r} file: asset.extras.kiln.format is missing")
    lobes = kiln.get("lobes")
    if lobes != {"near": NEAR_LOBES, "far": FAR_LOBES}:
        raise ValueError(f"file has lobes {lobes}, expected near {NEAR_LOBES} and far {FAR_LOBES}")
    return kiln


def _clear_color(kiln: dict) -> np.ndarray:
    clear = kiln.get("clear_color")
    if not (isinstance(clear, list) and len(clear) == 3 and all(_is_byte(c) for c in clear)):
        raise ValueError(f"kiln.clear_color must be 3 integers in 0..255, got {clear!r}")
    return np.array(clear, dtype=np.uint8)


def _is_byte(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 255


def _read_primitive(gltf: dict, binary: bytes, primitive: dict) -> dict:
    """vertices [U, 3] float32, faces [F, 3] uint32 (local), lobes, codes with L = NEAR_LOBES."""
    if primitive.get("mode", _TRIANGLES) != _TRIANGLES:
        raise ValueError(f"primitive mode {primitive.get('mode')}, expected TRIANGLES")
    attributes = primitive.get("attributes", {})
    lobes = sum(f"_sg_mean_{i}" in attributes for i in range(NEAR_LOBES))
    if lobes not in (NEAR_LOBES, FAR_LOBES):
        raise ValueError(f"primitive has {lobes} lobes, expected {NEAR_LOBES} or {FAR_LOBES}")

    def read(name: str, widths: tuple[int, ...], dtype: str) -> np.ndarray:
        if name not in attributes:
            raise ValueError(f"primitive has no {name} attribute")
        values = _read_accessor(gltf, binary, attributes[name])
        if values.dtype != np.dtype(dtype) or values.shape[1] not in widths:
            raise ValueError(f"{name} is {values.dtype} x{values.shape[1]}, expected {dtype}")
        return values

    vertices = read("POSITION", (3,), "float32")
    count = len(vertices)
    codes = {
        "diffuse": read("COLOR_0", (3, 4), "uint8")[:, :3],
        "mean": np.zeros((count, NEAR_LOBES, 3), np.uint8),
        "colour": np.zeros((count, NEAR_LOBES, 3), np.uint8),
        "sharpness": np.zeros((count, NEAR_LOBES), np.uint8),
    }
    for lobe in range(lobes):
        codes["mean"][:, lobe] = read(f"_sg_mean_{lobe}", (3,), "uint8")
        codes["colour"][:, lobe] = read(f"_sg_color_{lobe}", (3,), "uint8")
        codes["sharpness"][:, lobe] = read(f"_sg_scale_{lobe}", (1,), "uint8")[:, 0]
    if any(len(value) != count for value in codes.values()):
        raise ValueError("primitive attributes differ in vertex count")
    if "indices" in primitive:
        indices = _read_accessor(gltf, binary, primitive["indices"])
        if indices.shape[1] != 1 or indices.dtype.kind != "u":
            raise ValueError(f"indices are {indices.dtype} x{indices.shape[1]}, expected uint")
        indices = indices[:, 0].astype(np.uint32)
    else:
        indices = np.arange(count, dtype=np.uint32)
    if len(indices) % 3 or (len(indices) and indices.max() >= count):
        raise ValueError(f"{len(indices)} indices into {count} vertices do not make triangles")
    return {"vertices": vertices, "faces": indices.reshape(-1, 3), "lobes": lobes, "codes": codes}


def _read_accessor(gltf: dict, binary: bytes, index) -> np.ndarray:
    """Accessor `index` as an array [count, components] of its component type (a copy),
    honouring bufferView byteOffset/byteStride and accessor byteOffset."""
    try:
        accessor = gltf["accessors"][index]
        dtype = _COMPONENT_DTYPES[accessor["componentType"]]
        width = _TYPE_WIDTHS[accessor["type"]]
        count = accessor["count"]
        view = gltf["bufferViews"][accessor["bufferView"]]
    except (KeyError, IndexError, TypeError) as error:
        raise ValueError(f"accessor {index} is not a plain accessor: {error!r}") from error
    if "sparse" in accessor or view.get("buffer", 0) != 0:
        raise ValueError(f"accessor {index} is sparse or not in the GLB buffer")
    element = dtype.itemsize * width
    stride = view.get("byteStride", element)
    start = view.get("byteOffset", 0) + accessor.get("byteOffset", 0)
    end = start + stride * (count - 1) + element if count else start
    if end > view.get("byteOffset", 0) + view["byteLength"] or end > len(binary):
        raise ValueError(f"accessor {index} runs past its bufferView or the BIN chunk")
    if stride < element or start % dtype.itemsize or stride % dtype.itemsize:
        raise ValueError(f"accessor {index} has a misaligned offset {start} or stride {stride}")
    if count == 0:
        return np.zeros((0, width), dtype=dtype.newbyteorder("="))
    array = np.ndarray(
        (count, width), dtype=dtype, buffer=binary, offset=start, strides=(stride, dtype.itemsize)
    )
    return array.astype(dtype.newbyteorder("="), copy=True)


# --- "bog-triplane-sg" ----------------------------------------------------------------------


def _encode_textured(asset: TexturedAsset, vertices: np.ndarray, faces: np.ndarray) -> bytes:
    builder = _BinaryBuilder()
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    diffuse = np.round(vertex_diffuse(asset.planes, asset.voxels, vertices) * 255.0)
    attributes = {
        "POSITION": builder.add(
            vertices, _FLOAT, "VEC3", _ARRAY_BUFFER, min=_floats(low), max=_floats(high)
        ),
        "COLOR_0": builder.add_codes(diffuse.astype(np.uint8)),
    }
    flat = faces.astype("<u4").reshape(-1, 1)
    indices = builder.add(flat, _UNSIGNED_INT, "SCALAR", _ELEMENT_ARRAY_BUFFER)
    primitive = {"attributes": attributes, "indices": indices, "mode": _TRIANGLES}
    images, textures = [], []
    for name, atlas in _texture_atlases(asset):
        view = builder.add_view(_png(atlas))
        images.append({"bufferView": view, "mimeType": _PNG, "name": name})
        textures.append({"sampler": 0, "source": len(images) - 1, "name": name})
    gltf = {
        "asset": {"version": "2.0", "generator": GENERATOR, "extras": _textured_extras(asset)},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "kiln"}],
        "meshes": [{"name": "kiln", "primitives": [primitive]}],
        "samplers": [
            {
                "magFilter": _LINEAR,
                "minFilter": _LINEAR,
                "wrapS": _CLAMP_TO_EDGE,
                "wrapT": _CLAMP_TO_EDGE,
            }
        ],
        "images": images,
        "textures": textures,
        "accessors": builder.accessors,
        "bufferViews": builder.views,
        "buffers": [{"byteLength": builder.length}],
    }
    return _glb(gltf, builder.payload())


def _plane_groups(plane: np.ndarray) -> np.ndarray:
    """One plane [P, P, C] as its RGBA groups [G, P, P, 4]."""
    return np.moveaxis(plane.reshape(*plane.shape[:2], GROUPS, 4), 2, 0)


def _texture_atlases(asset: TexturedAsset) -> list[tuple[str, np.ndarray]]:
    """(name, atlas image [H, W, 4] uint8) of every texture, in texture order."""
    planes = [
        (f"plane_{n}", _to_atlas(_plane_groups(p)))
        for n, p in zip(PLANE_NAMES, asset.planes, strict=True)
    ]
    voxels = [
        (f"voxels_group_{g}", _to_atlas(asset.voxels[..., 4 * g : 4 * g + 4]))
        for g in range(GROUPS)
    ]
    return planes + voxels


def _atlas_grid(tiles: int, tile: int, max_side: int = MAX_ATLAS_SIDE) -> tuple[int, int]:
    """(rows, columns) of an atlas of `tiles` tiles of `tile` pixels a side."""
    rows = max(1, min(tiles, max_side // tile))
    return rows, math.ceil(tiles / rows)


def _to_atlas(tiles: np.ndarray, max_side: int = MAX_ATLAS_SIDE) -> np.ndarray:
    """Tiles [K, N, N, 4] as one image [rows N, columns N, 4], tile k at column k // rows and
    row k % rows; unused tiles 0."""
    count, size = tiles.shape[:2]
    rows, columns = _atlas_grid(count, size, max_side)
    padded = np.zeros((rows * columns, size, size, 4), np.uint8)
    padded[:count] = tiles
    # [columns, rows, N, N, 4] -> [rows, N, columns, N, 4]
    grid = padded.reshape(columns, rows, size, size, 4).transpose(1, 2, 0, 3, 4)
    return grid.reshape(rows * size, columns * size, 4)


def _from_atlas(image: np.ndarray, count: int, size: int, max_side: int = MAX_ATLAS_SIDE):
    """The tiles [K, N, N, 4] of an atlas `_to_atlas` made."""
    rows, columns = _atlas_grid(count, size, max_side)
    if image.shape != (rows * size, columns * size, 4):
        raise ValueError(f"atlas is {image.shape}, expected {(rows * size, columns * size, 4)}")
    grid = image.reshape(rows, size, columns, size, 4).transpose(2, 0, 1, 3, 4)
    return grid.reshape(rows * columns, size, size, 4)[:count]


def _atlas_manifest(count: int, size: int) -> dict:
    rows, columns = _atlas_grid(count, size)
    return {
        "tile": size,
        "tiles": count,
        "rows": rows,
        "columns": columns,
        "width": columns * size,
        "height": rows * size,
    }


def _png(image: np.ndarray) -> bytes:
    """Lossless RGBA PNG bytes, no colour or gamma chunks: the same bytes every time."""
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, np.uint8)).save(out, format="PNG")
    return out.getvalue()


def _read_png(raw: bytes, shape: tuple[int, ...]) -> np.ndarray:
    """The RGBA pixels [H, W, 4] of PNG bytes, which must have the `shape` expected."""
    with warnings.catch_warnings():
        # Atlases of the largest configs pass Pillow's decompression-bomb warning size.
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            with Image.open(io.BytesIO(raw)) as image:
                if image.format != "PNG" or image.mode != "RGBA":
                    raise ValueError(f"image is {image.format} {image.mode}, expected PNG RGBA")
                if (image.height, image.width) != shape[:2]:
                    raise ValueError(f"image is {image.width} x {image.height}, expected {shape}")
                pixels = np.asarray(image.convert("RGBA"), np.uint8)
        except (OSError, Image.DecompressionBombError) as error:
            raise ValueError(f"image is not a readable PNG: {error}") from error
    return pixels


def _textured_extras(asset: TexturedAsset) -> dict:
    P, V = asset.triplane_resolution, asset.voxel_resolution
    vertices = np.asarray(asset.vertices, "<f4")
    kiln = {
        "format": TEXTURED_FORMAT,
        "channels": list(CHANNEL_NAMES),
        "groups": [list(CHANNEL_NAMES[4 * g : 4 * g + 4]) for g in range(GROUPS)],
        "lobes": LOBES,
        "feature_scale": FEATURE_SCALE,
        "feature": "f = feature_scale * (2 * (t_xy + t_xz + t_yz + t_voxels) - 4), per channel",
        "code": "u = 1 / (1 + exp(-f))",
        "decodings": dict(DECODINGS),
        "sharpness_range": [SHARPNESS_MIN, SHARPNESS_MAX],
        "shading": "clip(diffuse + sum_i sg_color_i exp(sg_scale_i (dot(sg_mean_i, d) - 1)),"
        " 0, 1), d the unit view direction (camera to surface), all lobes",
        "contraction": "z = x if |x| <= 1 else (2 - 1 / |x|) x / |x|, of the fragment's"
        " interpolated position x",
        "sampling": "texture coordinate (z + 2) / 4 per axis; LINEAR, CLAMP_TO_EDGE: bilinear"
        " planes, trilinear voxels, texel i centred at (i + 0.5) / N",
        "images": "PNG RGBA8, read exactly: no colour-space conversion, no premultiplied alpha"
        " (alpha is a channel), no flip",
        "planes": {
            "resolution": P,
            "names": list(PLANE_NAMES),
            "axes": [list(a) for a in PLANE_AXES],
            "textures": [0, 1, 2],
            "atlas": _atlas_manifest(GROUPS, P),
        },
        "voxels": {
            "resolution": V,
            "textures": [3 + g for g in range(GROUPS)],
            "atlas": _atlas_manifest(V, V),
        },
        "clear_color": [int(c) for c in asset.clear],
        "bounds": {"min": _floats(vertices.min(axis=0)), "max": _floats(vertices.max(axis=0))},
    }
    return {**asset.extras, "kiln": kiln}


def _decode_textured(gltf: dict, binary: bytes) -> TexturedAsset:
    kiln = gltf["asset"]["extras"]["kiln"]
    if kiln.get("channels") != list(CHANNEL_NAMES) or kiln.get("feature_scale") != FEATURE_SCALE:
        raise ValueError("file's channels or feature_scale differ from this decoder's")
    meshes = gltf.get("meshes", [])
    if len(meshes) != 1 or len(meshes[0]["primitives"]) != 1:
        raise ValueError(f"expected one mesh with one primitive, found {len(meshes)} meshes")
    primitive = meshes[0]["primitives"][0]
    vertices = _read_accessor(gltf, binary, primitive["attributes"]["POSITION"])
    if vertices.dtype != np.float32 or vertices.shape[1] != 3:
        raise ValueError(f"POSITION is {vertices.dtype} x{vertices.shape[1]}, expected float32 x3")
    indices = _read_accessor(gltf, binary, primitive["indices"])
    if indices.dtype != np.uint32 or len(indices) % 3 or indices.max() >= len(vertices):
        raise ValueError(f"{len(indices)} {indices.dtype} indices do not make triangles")
    P, V = kiln["planes"]["resolution"], kiln["voxels"]["resolution"]
    planes = [
        _from_atlas(_texture_pixels(gltf, binary, t, _atlas_manifest(GROUPS, P)), GROUPS, P)
        for t in kiln["planes"]["textures"]
    ]
    groups = [
        _from_atlas(_texture_pixels(gltf, binary, t, _atlas_manifest(V, V)), V, V)
        for t in kiln["voxels"]["textures"]
    ]
    extras = {key: value for key, value in gltf["asset"]["extras"].items() if key != "kiln"}
    return TexturedAsset(
        vertices=vertices,
        faces=indices.reshape(-1, 3),
        planes=np.stack([np.moveaxis(p, 0, 2).reshape(P, P, CHANNELS) for p in planes]),
        voxels=np.concatenate(groups, axis=-1),
        clear=_clear_color(kiln),
        extras=extras,
    )


def _texture_pixels(gltf: dict, binary: bytes, texture: int, atlas: dict) -> np.ndarray:
    """The RGBA pixels of glTF texture `texture`'s image (a PNG in a bufferView)."""
    image = gltf["images"][gltf["textures"][texture]["source"]]
    if image.get("mimeType") != _PNG:
        raise ValueError(f"texture {texture}'s image is not {_PNG}")
    view = gltf["bufferViews"][image["bufferView"]]
    start = view.get("byteOffset", 0)
    if start + view["byteLength"] > len(binary):
        raise ValueError(f"image of texture {texture} runs past the BIN chunk")
    raw = binary[start : start + view["byteLength"]]
    return _read_png(raw, (atlas["height"], atlas["width"], 4))
