"""The poses stage as a job stage: `input/` -> `poses/`.

Photos: `pipeline.poses.estimate_poses` (pycolmap) writes `poses/sparse/` (undistorted PINHOLE
model), `poses/images/` (undistorted photos), `poses/poses.json` and `poses/colmap.log`.
A NeRF dataset brings its own cameras: then `poses/poses.json` says so (`"source":
"transforms.json"`) and later stages read the cameras from `input/`. For an unbounded scene (no
alpha channel) it also runs SfM for its sparse points only (`pipeline.poses.
points_for_given_cameras`, unless `poses.points_for_given_cameras` is off): `poses/points.npy`
holds them [P, 3] in the transforms' frame, for the field's point loss. A set SfM cannot
register gets no points and a note, not an error: the cameras are already known.
"""

from __future__ import annotations

import io
import tempfile
from pathlib import Path

import numpy as np

from pipeline.config import ReconstructionConfig
from pipeline.dataset import images_have_alpha
from pipeline.nerf_transforms import read_transforms
from pipeline.poses import estimate_poses, points_for_given_cameras
from workers.artifact_store import ArtifactStore
from workers.stage_manifest import job_key
from workers.stages.ingest import TRANSFORMS
from workers.stages.transfer import download, upload

TRANSFORMS_NOTE = "cameras from transforms.json"
POINTS = "poses/points.npy"


def cameras_from_transforms(store: ArtifactStore, job_id: str) -> bool:
    """Whether the job's cameras come with its input (a NeRF dataset) rather than from SfM."""
    return store.exists(job_key(job_id, f"input/{TRANSFORMS}"))


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    """Camera poses for the ingested photos; figures from `poses.json`."""
    if cameras_from_transforms(store, job_id):
        return _given_cameras(store, job_id, config, progress)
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


def given_camera_points(store: ArtifactStore, job_id: str) -> np.ndarray | None:
    """The sparse points found for a NeRF dataset's cameras, [P, 3] in its frame, or None."""
    key = job_key(job_id, POINTS)
    if not store.exists(key):
        return None
    return np.load(io.BytesIO(store.get_bytes(key)))


def _given_cameras(store: ArtifactStore, job_id: str, config, progress) -> dict:
    """A NeRF dataset's cameras: counted, and for an unbounded scene given SfM's points."""
    store.delete(job_key(job_id, POINTS))  # a re-run with the option off leaves none behind
    with tempfile.TemporaryDirectory(prefix="kiln-poses-") as tmp:
        folder = download(store, job_id, "input", Path(tmp) / "input")
        frames = read_transforms(folder / TRANSFORMS)
        summary = {"source": TRANSFORMS, "num_images": len(frames), "num_registered": len(frames)}
        paths = [frame.image_path for frame in frames]
        note = TRANSFORMS_NOTE
        if images_have_alpha(paths):
            note += "; masked (alpha): no sparse points needed"
        elif not config.poses.points_for_given_cameras:
            note += "; sparse points off (poses.points_for_given_cameras)"
        else:
            cameras = {str(f.image_path.relative_to(folder.resolve())): f.camera for f in frames}
            found = points_for_given_cameras(
                folder,
                cameras,
                Path(tmp) / "sfm",
                config.poses,
                seed=config.seed,
                progress=progress,
            )
            if len(found.points):
                buffer = io.BytesIO()
                np.save(buffer, found.points)
                store.put_bytes(job_key(job_id, POINTS), buffer.getvalue())
            summary |= {"num_points": len(found.points), "points_registered": found.registered}
            note += f"; {found.note}"
    store.put_json(job_key(job_id, "poses/poses.json"), {**summary, "note": note})
    progress(1.0, note)
    return {**summary, "note": note}
