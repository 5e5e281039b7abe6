"""glTF export of the baked spherical-Gaussian mesh: round trip, layout, determinism, and the
Khronos validator's verdict."""

import gzip
import json
import struct

import numpy as np
import pytest
import trimesh

from pipeline.baked_asset import BakedAsset
from pipeline.gltf_export import decode_glb, encode_glb, gzip_bytes, write_scene
from pipeline.spherical_gaussians import (
    DECODINGS,
    NEAR_LOBES,
    SHARPNESS_MAX,
    SHARPNESS_MIN,
)
from tests.gltf_validator import messages, validate_or_skip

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
