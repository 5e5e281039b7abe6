"""The poses stage as a job stage: `input/` -> `poses/`.

Photos: `pipeline.poses.estimate_poses` (pycolmap) writes `poses/sparse/` (undistorted PINHOLE
model), `poses/images/` (undistorted photos), `poses/poses.json` and `poses/colmap.log`.
A NeRF dataset brings its own cameras: then only `poses/poses.json` is written, saying so
(`"source": "transforms.json"`), and later stages read the cameras from `input/`.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from pipeline.config import ReconstructionConfig
from pipeline.poses import estimate_poses
from workers.artifact_store import ArtifactStore
from workers.stage_manifest import job_key
from workers.stages.ingest import TRANSFORMS
from workers.stages.transfer import download, upload

TRANSFORMS_NOTE = "cameras from transforms.json"


def cameras_from_transforms(store: ArtifactStore, job_id: str) -> bool:
    """Whether the job's cameras come with its input (a NeRF dataset) rather than from SfM."""
    return store.exists(job_key(job_id, f"input/{TRANSFORMS}"))


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    """Camera poses for the ingested photos; figures from `poses.json`."""
    if cameras_from_transforms(store, job_id):
        frames = len(json.loads(store.get_bytes(job_key(job_id, f"input/{TRANSFORMS}")))["frames"])
        summary = {"source": TRANSFORMS, "num_images": frames, "num_registered": frames}
        store.put_json(job_key(job_id, "poses/poses.json"), summary)
        progress(1.0, TRANSFORMS_NOTE)
        return {**summary, "note": TRANSFORMS_NOTE}
    with tempfile.TemporaryDirectory(prefix="kiln-poses-") as tmp:
        photos = download(store, job_id, "input", Path(tmp) / "input")
        result = estimate_poses(
            photos, Path(tmp) / "poses", config.poses, seed=config.seed, progress=progress
        )
        upload(store, Path(tmp) / "poses", job_id, "poses")
    summary = result.to_dict()
    return {
        "source": "colmap",
        "num_images": summary["num_images"],
        "num_registered": summary["num_registered"],
        "num_points": summary["num_points"],
        "mean_reprojection_error_px": summary["mean_reprojection_error"],
        "matcher": summary["matcher"],
    }
