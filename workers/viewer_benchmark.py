"""`kiln bench viewer`: the web viewer's frame time in headless Chromium.

Each scene is drawn at 1280x720 (or `--size`) from its first camera, `warmup` frames and then
`frames` frames, each waited for on the GPU (a 1-pixel readPixels) before the next starts:
- `kiln_sg`: the viewer's spherical-Gaussian shader (model A's per-vertex codes or model B's
  triplane + voxel textures, whichever the scene holds), no anti-aliasing;
- `kiln_sg_taa`: the same with temporal anti-aliasing (jittered draw + resolve pass);
- `plain`: the peer, the same buffers drawn with the diffuse vertex colour only: what a generic
  glTF viewer shows of the file, so the ratio is the price of view dependence.
Rows give the mean, median and p95 milliseconds per frame, the model drawn and the scene's
bytes on the GPU. Scenes: the bundled sample's ground-truth mesh (pipeline/sample_asset.py,
subdivided to about 530k faces, the size of a preview bake) as a BakedSDF asset and as a BOG
asset with seeded random textures at the default resolutions
(`pipeline/sample_asset.sample_textured_asset`), and
any exported `scene.glb[.gz]` named with `--scene`. Without a GPU Chromium renders with
SwiftShader on the CPU (the row says which renderer ran), so these times measure the CPU, not
what a GPU would do.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from pipeline.cameras import Camera
from pipeline.gltf_export import decode_glb, encode_glb, gzip_bytes
from pipeline.sample_asset import sample_asset, sample_textured_asset
from workers.benchmark_process import machine
from workers.headless_chromium import Chromium
from workers.viewer_driver import ViewerPage, serve_folder, write_export_folder

IMPLS = {"kiln_sg": ("sg", "off"), "kiln_sg_taa": ("sg", "taa"), "plain": ("plain", "off")}


def benchmark_viewer(
    scenes: list[Path] | None = None,
    size: tuple[int, int] = (1280, 720),
    frames: int = 60,
    warmup: int = 10,
    subdivisions: int = 2,
) -> dict:
    """The benchmark's JSON object (design.md, "Benchmarks")."""
    width, height = size
    rows, info = [], {}
    with tempfile.TemporaryDirectory(prefix="kiln-bench-viewer-") as tmp:
        cases = {
            f"bakedsdf_sample_{subdivisions}x": _sample_scene(subdivisions),
            f"bog_sample_{subdivisions}x": _sample_textured_scene(subdivisions),
        }
        for path in scenes or []:
            cases[_case_name(Path(path), cases)] = Path(path).read_bytes()
        with Chromium(width, height) as browser:
            for case, data in cases.items():
                folder = write_export_folder(Path(tmp) / case, _gzipped(data))
                with serve_folder(folder) as url:
                    viewer = ViewerPage(browser, url)
                    info = viewer.info()
                    scene = viewer.page.evaluate(
                        "({model: kiln.model, bytes: kiln.gpuBytes.total})"
                    )
                    camera = _first_camera(data)
                    for impl, (shader, aa) in IMPLS.items():
                        viewer.set(camera=camera, shader=shader, aa=aa, mode="full")
                        viewer.measure(warmup)
                        times = np.asarray(viewer.measure(frames))
                        rows.append(_row(case, impl, times, info["faces"], scene))
                    viewer.page.close()
    ratios = {}
    for case in cases:
        by_impl = {r["impl"]: r["ms_per_frame"] for r in rows if r["case"] == case}
        ratios[f"ms_per_frame.{case}.kiln_sg_over_plain"] = by_impl["kiln_sg"] / by_impl["plain"]
        ratios[f"ms_per_frame.{case}.kiln_sg_taa_over_plain"] = (
            by_impl["kiln_sg_taa"] / by_impl["plain"]
        )
    return {
        "bench": "viewer",
        "machine": machine(),
        "config": {
            "size": f"{width}x{height}",
            "frames": frames,
            "warmup": warmup,
            "renderer": info.get("renderer"),
            "webgl": info.get("version"),
            "browser": info.get("user_agent"),
        },
        "rows": rows,
        "ratios": ratios,
    }


def _sample_scene(subdivisions: int) -> bytes:
    return encode_glb(sample_asset(subdivisions=subdivisions, views=1, width=1280, height=720))


def _sample_textured_scene(subdivisions: int) -> bytes:
    asset = sample_textured_asset(subdivisions=subdivisions, views=1, width=1280, height=720)
    return encode_glb(asset)


def _case_name(path: Path, taken) -> str:
    """A scene file's row name: its stem, or the job's id for a job's `export/scene.glb[.gz]`,
    made unique among `taken`."""
    name = path.name.split(".")[0]
    if name == "scene" and path.parent.name == "export" and path.parent.parent.name:
        name = path.parent.parent.name
    unique, count = name, 1
    while unique in taken:
        count += 1
        unique = f"{name}_{count}"
    return unique


def _gzipped(data: bytes) -> bytes:
    return data if data[:2] == b"\x1f\x8b" else gzip_bytes(data)


def _first_camera(data: bytes) -> Camera | None:
    import gzip

    glb = gzip.decompress(data) if data[:2] == b"\x1f\x8b" else data
    cameras = decode_glb(glb).extras.get("cameras", [])
    return Camera.from_dict(cameras[0]) if cameras else None


def _row(case: str, impl: str, times: np.ndarray, faces: float, scene: dict) -> dict:
    return {
        "case": case,
        "impl": impl,
        "model": scene["model"],
        "gpu_bytes": int(scene["bytes"]),
        "faces": int(faces),
        "frames": len(times),
        "ms_per_frame": float(times.mean()),
        "median_ms": float(np.median(times)),
        "p95_ms": float(np.percentile(times, 95)),
        "fps": float(1000.0 / times.mean()),
        "seconds": float(times.sum() / 1000.0),
    }
