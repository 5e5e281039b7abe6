"""glTF export of the baked spherical-Gaussian mesh: round trip, layout, determinism, and the
Khronos validator's verdict."""

import gzip
import io
import json
import struct

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from PIL import Image

from pipeline.baked_asset import BakedAsset
from pipeline.contraction import contract
from pipeline.gltf_export import (
    _from_atlas,
    _to_atlas,
    decode_glb,
    encode_glb,
    gzip_bytes,
    write_scene,
)
from pipeline.spherical_gaussians import (
    DECODINGS,
    NEAR_LOBES,
    SHARPNESS_MAX,
    SHARPNESS_MIN,
)
from pipeline.textured_asset import TexturedAsset
from pipeline.volume_textures import (
    CHANNEL_NAMES,
    CHANNELS,
    FEATURE_SCALE,
    byte_texel,
    codes_from_features,
)
from pipeline.volume_textures import features as _features
from tests.gltf_validator import messages, validate_or_skip

features = jax.jit(_features, static_argnums=3)

EXTRAS = {"transform": [[2.0, 0.0, 0.0, 0.5], [0.0, 2.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0]]}


def icosphere_asset(near_rule: str = "upper", seed: int = 0) -> BakedAsset:
    """An icosphere with random codes; `near_rule`: "upper" (faces above z = 0 near), "all"
    or "none"."""
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.3)
    rng = np.random.default_rng(seed)
    count = len(mesh.vertices)
    lobes = NEAR_LOBES

    def codes(*shape):
        return rng.integers(0, 256, (count, *shape), dtype=np.uint8)

    near = {
        "upper": mesh.triangles_center[:, 2] > 0,
        "all": np.ones(len(mesh.faces), bool),
        "none": np.zeros(len(mesh.faces), bool),
    }[near_rule]
    return BakedAsset(
        vertices=mesh.vertices.astype(np.float32),
        faces=mesh.faces.astype(np.uint32),
        near=near,
        codes={
            "diffuse": codes(3),
            "mean": codes(lobes, 3),
            "colour": codes(lobes, 3),
            "sharpness": codes(lobes),
        },
        clear=np.array([12, 200, 255], np.uint8),
        extras=EXTRAS,
    )


def split_glb(data: bytes) -> tuple[dict, bytes]:
    """Reference GLB reader: (JSON, BIN) of a two-chunk GLB."""
    magic, version, total = struct.unpack_from("<4sII", data)
    assert (magic, version, total) == (b"glTF", 2, len(data))
    json_length, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == 0x4E4F534A
    bin_start = 20 + json_length
    bin_length, bin_type = struct.unpack_from("<II", data, bin_start)
    assert bin_type == 0x004E4942 and bin_start + 8 + bin_length == total
    return json.loads(data[20:bin_start]), data[bin_start + 8 :]


def join_glb(gltf: dict, binary: bytes) -> bytes:
    text = json.dumps(gltf).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    header = struct.pack("<4sII", b"glTF", 2, 28 + len(text) + len(binary))
    return (
        header
        + struct.pack("<II", len(text), 0x4E4F534A)
        + text
        + struct.pack("<II", len(binary), 0x004E4942)
        + binary
    )


def near_first(asset: BakedAsset) -> np.ndarray:
    """Face order of the decoded asset: near faces, then far, each in their order."""
    return np.concatenate([np.flatnonzero(asset.near), np.flatnonzero(~asset.near)])


@pytest.fixture(scope="module")
def asset() -> BakedAsset:
    return icosphere_asset()


def test_decode_inverts_encode_per_face_corner(asset):
    back = decode_glb(encode_glb(asset))
    order = near_first(asset)
    faces, near = asset.faces[order], asset.near[order]
    np.testing.assert_array_equal(back.near, near)
    np.testing.assert_array_equal(back.vertices[back.faces], asset.vertices[faces])
    np.testing.assert_array_equal(back.codes["diffuse"][back.faces], asset.codes["diffuse"][faces])
    for key in ("mean", "colour", "sharpness"):
        got, want = back.codes[key][back.faces], asset.codes[key][faces]
        np.testing.assert_array_equal(got[near], want[near])
        np.testing.assert_array_equal(got[~near][:, :, :1], want[~near][:, :, :1])
        assert not got[~near][:, :, 1:].any(), f"far vertices must have {key} lobes 1.. zero"
    np.testing.assert_array_equal(back.clear, asset.clear)
    assert back.extras == EXTRAS
    assert back.vertices.dtype == np.float32 and back.faces.dtype == np.uint32


def test_shared_vertices_are_duplicated_and_numbered_in_first_use_order(asset):
    back = decode_glb(encode_glb(asset))
    near_ids = np.unique(asset.faces[asset.near])
    far_ids = np.unique(asset.faces[~asset.near])
    assert np.intersect1d(near_ids, far_ids).size > 0, "the test asset must share vertices"
    assert len(back.vertices) == len(near_ids) + len(far_ids)
    for kind in (back.near, ~back.near):
        flat = back.faces[kind].reshape(-1)
        ids, first = np.unique(flat, return_index=True)
        np.testing.assert_array_equal(flat[np.sort(first)], np.arange(len(ids)) + flat.min())


def test_only_near_faces_give_one_primitive():
    asset = icosphere_asset("all")
    gltf, _ = split_glb(encode_glb(asset))
    assert len(gltf["meshes"][0]["primitives"]) == 1
    back = decode_glb(encode_glb(asset))
    assert back.near.all()
    np.testing.assert_array_equal(back.vertices[back.faces], asset.vertices[asset.faces])
    np.testing.assert_array_equal(back.codes["mean"][back.faces], asset.codes["mean"][asset.faces])


def test_only_far_faces_give_one_primitive():
    asset = icosphere_asset("none")
    back = decode_glb(encode_glb(asset))
    assert not back.near.any() and back.extras == EXTRAS
    np.testing.assert_array_equal(back.vertices[back.faces], asset.vertices[asset.faces])
    assert not back.codes["sharpness"][:, 1:].any()


def test_layout(asset):
    gltf, binary = split_glb(encode_glb(asset))
    assert gltf["asset"]["generator"] == "Kiln" and gltf["asset"]["version"] == "2.0"
    assert gltf["scenes"][gltf["scene"]]["nodes"] == [0] and gltf["nodes"][0]["mesh"] == 0
    near_primitive, far_primitive = gltf["meshes"][0]["primitives"]
    lobe_names = ["_sg_mean_{}", "_sg_color_{}", "_sg_scale_{}"]
    for primitive, lobes in ((near_primitive, 3), (far_primitive, 1)):
        expected = {"POSITION", "COLOR_0"}
        expected |= {name.format(i) for name in lobe_names for i in range(lobes)}
        assert set(primitive["attributes"]) == expected and primitive["mode"] == 4
        indices = gltf["accessors"][primitive["indices"]]
        assert (indices["componentType"], indices["type"]) == (5125, "SCALAR")
        assert gltf["bufferViews"][indices["bufferView"]]["target"] == 34963
        position = gltf["accessors"][primitive["attributes"]["POSITION"]]
        assert (position["componentType"], position["type"]) == (5126, "VEC3")
        assert "min" in position and "max" in position
        for name, index in primitive["attributes"].items():
            accessor = gltf["accessors"][index]
            view = gltf["bufferViews"][accessor["bufferView"]]
            assert view["byteOffset"] % 4 == 0 and view.get("byteStride", 12) % 4 == 0
            if name != "POSITION":
                assert accessor["componentType"] == 5121 and accessor["normalized"]
                assert view["byteStride"] == 4
                assert accessor["type"] == ("SCALAR" if name.startswith("_sg_scale") else "VEC3")
    assert gltf["buffers"] == [{"byteLength": len(binary)}]
    kiln = gltf["asset"]["extras"]["kiln"]
    assert kiln == {
        "format": "bakedsdf-sg",
        "lobes": {"near": 3, "far": 1},
        "decodings": DECODINGS,
        "sharpness_range": [SHARPNESS_MIN, SHARPNESS_MAX],
        "clear_color": [12, 200, 255],
        "bounds": {
            "min": asset.vertices.min(axis=0).tolist(),
            "max": asset.vertices.max(axis=0).tolist(),
        },
    }
    assert gltf["asset"]["extras"]["transform"] == EXTRAS["transform"]


def test_decoder_reads_interleaved_attributes_and_vec4_colour(asset):
    """The same codes in one interleaved bufferView per primitive (stride 4 x attributes, each
    accessor at its own byteOffset) and COLOR_0 as VEC4 decode to the same asset."""
    gltf, binary = split_glb(encode_glb(asset))
    for primitive in gltf["meshes"][0]["primitives"]:
        names = [name for name in primitive["attributes"] if name != "POSITION"]
        columns = []
        for name in names:
            accessor = gltf["accessors"][primitive["attributes"][name]]
            view = gltf["bufferViews"][accessor["bufferView"]]
            rows = np.frombuffer(binary, np.uint8, view["byteLength"], view["byteOffset"])
            columns.append(rows.reshape(accessor["count"], 4))
        interleaved = np.concatenate(columns, axis=1).tobytes()
        gltf["bufferViews"].append(
            {
                "buffer": 0,
                "byteOffset": len(binary),
                "byteLength": len(interleaved),
                "byteStride": 4 * len(names),
                "target": 34962,
            }
        )
        binary += interleaved
        for slot, name in enumerate(names):
            accessor = gltf["accessors"][primitive["attributes"][name]]
            accessor.update(bufferView=len(gltf["bufferViews"]) - 1, byteOffset=4 * slot)
        gltf["accessors"][primitive["attributes"]["COLOR_0"]]["type"] = "VEC4"
    gltf["buffers"][0]["byteLength"] = len(binary)
    back = decode_glb(join_glb(gltf, binary))
    want = decode_glb(encode_glb(asset))
    np.testing.assert_array_equal(back.faces, want.faces)
    for key in want.codes:
        np.testing.assert_array_equal(back.codes[key], want.codes[key])


def test_encoding_is_deterministic(asset):
    copy = BakedAsset(
        asset.vertices.copy(),
        asset.faces.copy(),
        asset.near.copy(),
        {key: value.copy() for key, value in asset.codes.items()},
        asset.clear.copy(),
        json.loads(json.dumps(asset.extras)),
    )
    assert encode_glb(asset) == encode_glb(copy)
    glb = encode_glb(asset)
    assert gzip_bytes(glb) == gzip_bytes(glb)
    assert gzip.decompress(gzip_bytes(glb)) == glb


def test_write_scene_writes_glb_and_its_gzip(asset, tmp_path):
    sizes = write_scene(tmp_path / "export", asset)
    glb = (tmp_path / "export" / "scene.glb").read_bytes()
    packed = (tmp_path / "export" / "scene.glb.gz").read_bytes()
    assert glb == encode_glb(asset) and gzip.decompress(packed) == glb
    assert sizes == {"scene.glb": len(glb), "scene.glb.gz": len(packed)}
    assert len(packed) < len(glb)


@pytest.mark.parametrize("near_rule", ["upper", "all", "none"])
def test_khronos_validator_reports_no_issues(near_rule, tmp_path):
    path = tmp_path / "scene.glb"
    path.write_bytes(encode_glb(icosphere_asset(near_rule)))
    report = validate_or_skip(path)
    assert messages(report) == [], "no errors, warnings, infos or hints"
    issues = report["issues"]
    assert (issues["numErrors"], issues["numWarnings"], issues["numInfos"]) == (0, 0, 0)
    assert report["info"]["drawCallCount"] == (2 if near_rule == "upper" else 1)


def test_khronos_validator_catches_unaligned_attributes(asset, tmp_path):
    """The check above has teeth: a 3-byte stride on COLOR_0 is an error."""
    gltf, binary = split_glb(encode_glb(asset))
    accessor = gltf["accessors"][gltf["meshes"][0]["primitives"][0]["attributes"]["COLOR_0"]]
    del gltf["bufferViews"][accessor["bufferView"]]["byteStride"]
    path = tmp_path / "unaligned.glb"
    path.write_bytes(join_glb(gltf, binary))
    codes = [m["code"] for m in validate_or_skip(path)["issues"]["messages"]]
    assert "MESH_PRIMITIVE_ACCESSOR_UNALIGNED" in codes


def plain_gltf_glb() -> bytes:
    """A valid GLB that is not a Kiln file: one triangle, no extras."""
    binary = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32).tobytes()
    gltf = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": [{"buffer": 0, "byteLength": len(binary)}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
    }
    return join_glb(gltf, binary)


def overrun_accessor(asset: BakedAsset) -> bytes:
    gltf, binary = split_glb(encode_glb(asset))
    gltf["accessors"][0]["count"] *= 10
    return join_glb(gltf, binary)


def malformed_mesh(asset: BakedAsset) -> bytes:
    gltf, binary = split_glb(encode_glb(asset))
    gltf["meshes"] = [5]
    return join_glb(gltf, binary)


@pytest.mark.parametrize(
    "make_bytes, match",
    [
        (lambda a: b"", "not a GLB"),
        (lambda a: b"PK\x03\x04" + bytes(64), "not a GLB"),
        (lambda a: encode_glb(a)[:-8], "past the end|says"),
        (lambda a: plain_gltf_glb(), "not a Kiln"),
        (overrun_accessor, "runs past"),
        (malformed_mesh, "not in Kiln's"),
    ],
    ids=["empty", "zip", "truncated", "plain-gltf", "accessor-overrun", "malformed-mesh"],
)
def test_bad_bytes_raise_value_error(asset, make_bytes, match):
    with pytest.raises(ValueError, match=match):
        decode_glb(make_bytes(asset))


def test_encode_refuses_what_it_cannot_write(asset):
    empty = BakedAsset(
        asset.vertices,
        np.zeros((0, 3), np.uint32),
        np.zeros(0, bool),
        asset.codes,
        asset.clear,
    )
    with pytest.raises(ValueError, match="no faces"):
        encode_glb(empty)
    reserved = BakedAsset(
        asset.vertices, asset.faces, asset.near, asset.codes, asset.clear, {"kiln": 1}
    )
    with pytest.raises(ValueError, match="kiln"):
        encode_glb(reserved)


# --- "bog-triplane-sg": the triplane + voxel textured asset ---------------------------------


def textured_asset(P: int = 16, V: int = 8, seed: int = 0) -> TexturedAsset:
    """An icosphere, partly outside the unit ball, with random uint8 textures."""
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.3)
    rng = np.random.default_rng(seed)
    return TexturedAsset(
        vertices=mesh.vertices.astype(np.float32),
        faces=mesh.faces.astype(np.uint32),
        planes=rng.integers(0, 256, (3, P, P, CHANNELS), dtype=np.uint8),
        voxels=rng.integers(0, 256, (V, V, V, CHANNELS), dtype=np.uint8),
        clear=np.array([12, 200, 255], np.uint8),
        extras=EXTRAS,
    )


@pytest.fixture(scope="module")
def textured() -> TexturedAsset:
    return textured_asset()


@pytest.fixture(scope="module")
def textured_glb(textured) -> bytes:
    return encode_glb(textured)


def viewer_textures(gltf: dict, binary: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Reference reader, as a viewer would rebuild the textures from the manifest alone:
    (planes [3, P, P, 24], voxels [V, V, V, 24]) uint8."""
    kiln = gltf["asset"]["extras"]["kiln"]

    def pixels(texture: int) -> np.ndarray:
        image = gltf["images"][gltf["textures"][texture]["source"]]
        view = gltf["bufferViews"][image["bufferView"]]
        raw = binary[view["byteOffset"] : view["byteOffset"] + view["byteLength"]]
        return np.asarray(Image.open(io.BytesIO(raw)))

    def tiles(image: np.ndarray, atlas: dict) -> list[np.ndarray]:
        n, rows = atlas["tile"], atlas["rows"]
        return [
            image[(k % rows) * n : (k % rows + 1) * n, (k // rows) * n : (k // rows + 1) * n]
            for k in range(atlas["tiles"])
        ]

    index = {name: c for c, name in enumerate(kiln["channels"])}
    P, V = kiln["planes"]["resolution"], kiln["voxels"]["resolution"]
    planes = np.zeros((3, P, P, 24), np.uint8)
    for k, texture in enumerate(kiln["planes"]["textures"]):
        for group, tile in zip(
            kiln["groups"], tiles(pixels(texture), kiln["planes"]["atlas"]), strict=True
        ):
            for component, name in enumerate(group):
                planes[k, ..., index[name]] = tile[..., component]
    voxels = np.zeros((V, V, V, 24), np.uint8)
    for group, texture in zip(kiln["groups"], kiln["voxels"]["textures"], strict=True):
        for z, tile in enumerate(tiles(pixels(texture), kiln["voxels"]["atlas"])):
            for component, name in enumerate(group):
                voxels[z, ..., index[name]] = tile[..., component]
    return planes, voxels


def test_textured_decode_inverts_encode(textured, textured_glb):
    back = decode_glb(textured_glb)
    assert isinstance(back, TexturedAsset)
    for name in ("vertices", "faces", "planes", "voxels", "clear"):
        want, got = getattr(textured, name), getattr(back, name)
        assert got.dtype == want.dtype, name
        np.testing.assert_array_equal(got, want)
    assert back.extras == EXTRAS


def test_textured_layout(textured, textured_glb):
    gltf, binary = split_glb(textured_glb)
    assert gltf["scenes"][gltf["scene"]]["nodes"] == [0] and gltf["nodes"][0]["mesh"] == 0
    (primitive,) = gltf["meshes"][0]["primitives"]
    assert set(primitive["attributes"]) == {"POSITION", "COLOR_0"} and primitive["mode"] == 4
    colour = gltf["accessors"][primitive["attributes"]["COLOR_0"]]
    assert (colour["componentType"], colour["type"], colour["normalized"]) == (5121, "VEC3", True)
    assert gltf["bufferViews"][colour["bufferView"]]["byteStride"] == 4
    indices = gltf["accessors"][primitive["indices"]]
    assert (indices["componentType"], indices["count"]) == (5125, 3 * len(textured.faces))
    assert gltf["samplers"] == [
        {"magFilter": 9729, "minFilter": 9729, "wrapS": 33071, "wrapT": 33071}
    ]
    assert [t["sampler"] for t in gltf["textures"]] == [0] * 9
    assert [t["source"] for t in gltf["textures"]] == list(range(9))
    for image in gltf["images"]:
        view = gltf["bufferViews"][image["bufferView"]]
        assert image["mimeType"] == "image/png" and "target" not in view
        assert view["byteOffset"] % 4 == 0
    kiln = gltf["asset"]["extras"]["kiln"]
    assert kiln["format"] == "bog-triplane-sg" and kiln["lobes"] == 3
    assert kiln["channels"] == list(CHANNEL_NAMES) and kiln["feature_scale"] == FEATURE_SCALE
    assert kiln["groups"][0] == ["diffuse.r", "diffuse.g", "diffuse.b", "sg_mean_0.x"]
    assert kiln["groups"][5] == ["sg_color_2.r", "sg_color_2.g", "sg_color_2.b", "sg_scale_2"]
    assert kiln["decodings"] == DECODINGS
    assert kiln["sharpness_range"] == [SHARPNESS_MIN, SHARPNESS_MAX]
    assert kiln["planes"] == {
        "resolution": 16,
        "names": ["xy", "xz", "yz"],
        "axes": [[0, 1], [0, 2], [1, 2]],
        "textures": [0, 1, 2],
        "atlas": {"tile": 16, "tiles": 6, "rows": 6, "columns": 1, "width": 16, "height": 96},
    }
    assert kiln["voxels"] == {
        "resolution": 8,
        "textures": [3, 4, 5, 6, 7, 8],
        "atlas": {"tile": 8, "tiles": 8, "rows": 8, "columns": 1, "width": 8, "height": 64},
    }
    assert kiln["clear_color"] == [12, 200, 255]
    assert kiln["bounds"]["min"] == textured.vertices.min(axis=0).tolist()
    planes, voxels = viewer_textures(gltf, binary)
    np.testing.assert_array_equal(planes, textured.planes)
    np.testing.assert_array_equal(voxels, textured.voxels)


def test_textured_colour_0_is_the_decoded_diffuse_at_the_vertices(textured, textured_glb):
    gltf, binary = split_glb(textured_glb)
    accessor = gltf["accessors"][gltf["meshes"][0]["primitives"][0]["attributes"]["COLOR_0"]]
    view = gltf["bufferViews"][accessor["bufferView"]]
    rows = np.frombuffer(binary, np.uint8, view["byteLength"], view["byteOffset"]).reshape(-1, 4)
    z = jnp.asarray(contract(textured.vertices))
    f = features(textured.planes, textured.voxels, z, byte_texel)
    want = np.asarray(codes_from_features(f)["diffuse"]) * 255
    assert np.abs(rows[:, :3].astype(float) - want).max() <= 0.5 + 1e-3
    assert not rows[:, 3].any() and len(rows) == len(textured.vertices)


def test_textured_encoding_is_deterministic_and_written_by_write_scene(textured, tmp_path):
    copy = TexturedAsset(
        textured.vertices.copy(),
        textured.faces.copy(),
        textured.planes.copy(),
        textured.voxels.copy(),
        textured.clear.copy(),
        json.loads(json.dumps(textured.extras)),
    )
    glb = encode_glb(textured)
    assert glb == encode_glb(copy)
    sizes = write_scene(tmp_path, textured)
    assert (tmp_path / "scene.glb").read_bytes() == glb
    assert sizes == {"scene.glb": len(glb), "scene.glb.gz": len(gzip_bytes(glb))}


def test_atlases_with_several_columns_round_trip():
    tiles = np.random.default_rng(1).integers(0, 256, (7, 4, 4, 4), dtype=np.uint8)
    atlas = _to_atlas(tiles, max_side=12)  # 3 tiles a column
    assert atlas.shape == (12, 12, 4)
    np.testing.assert_array_equal(atlas[4:8, 4:8], tiles[4])  # tile 4: column 1, row 1
    assert not atlas[4:12, 8:12].any()  # tiles 7 and 8 of the last column are unused
    np.testing.assert_array_equal(_from_atlas(atlas, 7, 4, max_side=12), tiles)


def test_khronos_validator_reports_no_errors_or_warnings_on_textured(textured_glb, tmp_path):
    path = tmp_path / "scene.glb"
    path.write_bytes(textured_glb)
    report = validate_or_skip(path)
    issues = report["issues"]
    assert (issues["numErrors"], issues["numWarnings"]) == (0, 0), messages(report, 1)
    # Infos only: the textures no material uses, and atlases 16 x 96 and 8 x 64.
    assert {m["code"] for m in issues["messages"]} <= {"UNUSED_OBJECT", "IMAGE_NPOT_DIMENSIONS"}
    assert report["info"]["drawCallCount"] == 1


def _with_kiln(glb: bytes, **changes) -> bytes:
    gltf, binary = split_glb(glb)
    gltf["asset"]["extras"]["kiln"].update(changes)
    return join_glb(gltf, binary)


def _with_image(glb: bytes, png: bytes) -> bytes:
    gltf, binary = split_glb(glb)
    gltf["bufferViews"].append({"buffer": 0, "byteOffset": len(binary), "byteLength": len(png)})
    gltf["images"][0]["bufferView"] = len(gltf["bufferViews"]) - 1
    binary += png
    gltf["buffers"][0]["byteLength"] = len(binary)
    return join_glb(gltf, binary)


def _png_bytes(array: np.ndarray) -> bytes:
    out = io.BytesIO()
    Image.fromarray(array).save(out, format="PNG")
    return out.getvalue()


@pytest.mark.parametrize(
    "make_bytes, match",
    [
        (lambda g: _with_kiln(g, feature_scale=2.0), "feature_scale"),
        (lambda g: _with_kiln(g, planes=5), "not in Kiln's 'bog-triplane-sg'"),
        (lambda g: _with_image(g, _png_bytes(np.zeros((8, 16, 4), np.uint8))), "expected"),
        (lambda g: _with_image(g, _png_bytes(np.zeros((96, 16, 3), np.uint8))), "RGBA"),
        (lambda g: _with_image(g, b"\x89PNG not really"), "readable PNG"),
    ],
    ids=["feature-scale", "malformed-manifest", "atlas-size", "rgb-image", "broken-png"],
)
def test_textured_bad_bytes_raise_value_error(textured_glb, make_bytes, match):
    with pytest.raises(ValueError, match=match):
        decode_glb(make_bytes(textured_glb))


def test_textured_asset_refuses_bad_shapes(textured):
    good = dict(vars(textured))
    for name, value in [
        ("planes", textured.planes[..., :23]),
        ("planes", textured.planes[:, :8]),
        ("voxels", textured.voxels[:4]),
        ("voxels", textured.voxels.astype(np.float32)),
        ("clear", np.zeros(4, np.uint8)),
        ("faces", textured.faces[:, :2]),
    ]:
        with pytest.raises(ValueError, match=name):
            TexturedAsset(**{**good, name: value})
    empty = TexturedAsset(**{**good, "faces": np.zeros((0, 3), np.uint32)})
    with pytest.raises(ValueError, match="no faces"):
        encode_glb(empty)
