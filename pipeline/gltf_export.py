"""glTF 2.0 export of a `BakedAsset` (the BakedSDF per-vertex spherical-Gaussian mesh) and its
decoder. This is the file users download: `scene.glb`, and `scene.glb.gz` to serve.

Layout (a binary glTF, GLB: a 12-byte header, one JSON chunk, one BIN chunk; little-endian):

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

`decode_glb` reads such a file back into a `BakedAsset`: the primitives' vertices one after the
other (near, then far), so a vertex shared by both comes back twice; the faces likewise, near
faces first, each kind in the order it was written, re-indexed to match; `near` from the
primitive a face came from; lobes 1.. of far-primitive vertices set to 0. It reads accessors
by their componentType, type, byteOffset and byteStride, so the same attributes interleaved, or
COLOR_0 as a VEC4, read back too.
"""

from __future__ import annotations

import gzip
import json
import struct
from pathlib import Path

import numpy as np

from pipeline.baked_asset import BakedAsset
from pipeline.spherical_gaussians import (
    DECODINGS,
    FAR_LOBES,
    NEAR_LOBES,
    SHARPNESS_MAX,
    SHARPNESS_MIN,
)

FORMAT = "bakedsdf-sg"
GENERATOR = "Kiln"

_MAGIC, _VERSION = b"glTF", 2
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TRIANGLES = 4
_FLOAT, _UNSIGNED_BYTE, _UNSIGNED_INT = 5126, 5121, 5125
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


def encode_glb(asset: BakedAsset) -> bytes:
    """The asset as GLB bytes, in the layout of the module docstring. Pure and deterministic."""
    if not len(asset.faces):
        raise ValueError("cannot export an asset with no faces")
    if "kiln" in asset.extras:
        raise ValueError("asset.extras must not hold 'kiln': the file's own facts go there")
    vertices = np.asarray(asset.vertices, dtype="<f4")
    faces = np.asarray(asset.faces, dtype=np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"faces index outside the {len(vertices)} vertices")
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


def decode_glb(data: bytes) -> BakedAsset:
    """A `BakedAsset` from GLB bytes written by `encode_glb` (or in the same layout).
    Raises ValueError when `data` is not a GLB, or not in this layout."""
    gltf, binary = _read_glb(data)
    try:
        return _decode_layout(gltf, binary)
    except (KeyError, IndexError, TypeError, AttributeError) as error:
        # Malformed JSON (a missing key, a string where an object belongs) ends up here.
        raise ValueError(f"GLB is not in Kiln's {FORMAT!r} layout: {error!r}") from error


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


def write_scene(folder: Path, asset: BakedAsset) -> dict:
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
        view = {"buffer": 0, "byteOffset": self.length, "byteLength": len(raw), "target": target}
        if stride is not None:
            view["byteStride"] = stride
        self._chunks.append(raw + b"\0" * (-len(raw) % 4))
        self.length += len(self._chunks[-1])
        self.views.append(view)
        accessor = {"bufferView": len(self.views) - 1, "componentType": component}
        if normalized:
            accessor["normalized"] = True
        accessor.update({"count": len(array), "type": type_, **bounds})
        self.accessors.append(accessor)
        return len(self.accessors) - 1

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
