"""The field stage (BakedSDF) as a job stage: posed images -> `field/`.

Reads the dataset from `poses/` (COLMAP) or, for a NeRF dataset, from `input/` (with the sparse
points the poses stage may have found for its cameras, `poses/points.npy`); trains on the
train split with `pipeline.sdf_training`; checkpoints go to `field/checkpoints/` (scratch state:
a re-run after a lost worker resumes from the last one). Writes:
  field/params.npz     the trained parameters (`pipeline.checkpoints.to_bytes`, with the step)
  field/field.json     what is needed to rebuild the field's specs: background, the scene
                       transform, the train and held-out image names
  field/heldout/*.png  renders of the held-out views
With `field.processes` > 1 the training runs as a gang of Ray actors joining `jax.distributed`
(workers/field_gang.py); the stage task then holds no CPU or GPU of its own.
Figures: steps, resumed_from, processes and devices (of the training group; with a gang also
replicas_identical: every process ended with the same parameters), sfm_points (the poses
stage's sparse points, which the point loss pins the surface to; 0 for a NeRF dataset's given
cameras), train_psnr (dB, last reporting window's batch), heldout_psnr (dB, mean over the
held-out views; null without a held-out split), per-view PSNR, rays_per_s, and the training
curve (`curve`: step, loss and batch PSNR in dB at each report of this run).

Masked or unbounded: a dataset whose images have an alpha channel (NeRF-synthetic) is a masked
object on `data.background`; anything else (photos) is an unbounded scene with no background
colour.
"""

from __future__ import annotations

import io
import tempfile
from pathlib import Path

import jax
import numpy as np
from PIL import Image

from pipeline.checkpoints import to_bytes
from pipeline.config import ReconstructionConfig
from pipeline.dataset import Dataset, images_have_alpha, load_dataset
from pipeline.ray_batches import pixel_set
from pipeline.sdf_training import (
    TrainProgress,
    TrainResult,
    build_specs,
    psnr,
    render_image,
    train_sdf_field,
)
from workers.artifact_store import ArtifactStore
from workers.stage_manifest import SCRATCH, job_key
from workers.stages.ingest import INPUT, TRANSFORMS
from workers.stages.poses import cameras_from_transforms, given_camera_points
from workers.stages.transfer import download

FOLDER = "field"
TRAIN_SHARE = 0.9  # of the stage's progress bar; rendering the held-out views is the rest
_BACKGROUNDS = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0)}


class StoreCheckpoints:
    """A `pipeline.checkpoints.CheckpointSink` in the artifact store: `step_<N>.npz` objects
    under `prefix`, the newest `keep` kept."""

    def __init__(self, store: ArtifactStore, prefix: str, keep: int = 2):
        self.store, self.prefix, self.keep = store, prefix, keep

    def save(self, step: int, data: bytes) -> None:
        self.store.put_bytes(f"{self.prefix}step_{step:09d}.npz", data)
        for old in self._keys()[: -self.keep]:
            self.store.delete(old)

    def latest(self) -> tuple[int, bytes] | None:
        keys = self._keys()
        if not keys:
            return None
        return int(keys[-1].rsplit("_", 1)[1].removesuffix(".npz")), self.store.get_bytes(keys[-1])

    def _keys(self) -> list[str]:
        keys = [info.key for info in self.store.list(self.prefix)]
        return sorted(k for k in keys if k.rsplit("/", 1)[-1].startswith("step_"))


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    """Train the field, render the held-out views; returns the figures."""
    with tempfile.TemporaryDirectory(prefix="kiln-field-") as tmp:
        dataset, background = load_job_dataset(store, job_id, config, Path(tmp))

    def report(progress_report: TrainProgress) -> None:
        progress(TRAIN_SHARE * progress_report.step / progress_report.steps, say(progress_report))

    if config.field.processes > 1:
        from workers.field_gang import train_as_gang  # Ray actors: loaded only for a gang

        gang = train_as_gang(store.url, job_id, config, report)
        specs = build_specs(config.field, background)
        result = TrainResult(
            gang["params"], specs, gang["history"], gang["seconds"], gang["resumed_from"]
        )
        group = {
            "processes": gang["processes"],
            "devices": gang["devices"],
            "replicas_identical": len(set(gang["digests"])) == 1,
        }
    else:
        result = train_on(store, job_id, config, dataset, background, report)
        group = {"processes": 1, "devices": jax.device_count()}
    store.put_bytes(
        job_key(job_id, f"{FOLDER}/params.npz"), to_bytes(result.params, config.field.steps)
    )
    store.put_json(job_key(job_id, f"{FOLDER}/field.json"), describe(dataset, background))
    heldout = _render_heldout(store, job_id, config, dataset, result, progress)
    history = result.history
    return {
        "steps": config.field.steps,
        "resumed_from": result.resumed_from,
        **group,
        "train_views": len(dataset.train),
        "sfm_points": 0 if dataset.points is None else len(dataset.points),
        "heldout_views": len(dataset.test),
        "train_psnr": history[-1].psnr if history else None,
        "heldout_psnr": float(np.mean(list(heldout.values()))) if heldout else None,
        "heldout_psnr_per_view": heldout,
        "rays_per_s": float(np.mean([h.rays_per_s for h in history])) if history else None,
        "background": None if background is None else config.data.background,
        "curve": {  # every `field.log_every` steps of this run (the dashboard draws it)
            "step": [h.step for h in history],
            "loss": [float(h.loss) for h in history],
            "psnr": [float(h.psnr) for h in history],
        },
    }


def train_on(
    store: ArtifactStore, job_id: str, config, dataset: Dataset, background, progress, mesh=None
) -> TrainResult:
    """`train_sdf_field` on the dataset's train split, with its SfM points, checkpointing to
    the stage's scratch folder; `mesh` spans the devices of a gang's processes."""
    images, cameras = dataset.subset(dataset.train)
    return train_sdf_field(
        pixel_set(images, cameras),
        config.field,
        background,
        seed=config.seed,
        progress=progress,
        checkpoints=StoreCheckpoints(store, job_key(job_id, f"{FOLDER}/{SCRATCH}")),
        mesh=mesh,
        points=dataset.points,
    )


def load_job_dataset(
    store: ArtifactStore, job_id: str, config: ReconstructionConfig, tmp: Path
) -> tuple[Dataset, tuple[float, float, float] | None]:
    """The job's posed dataset (downloaded into `tmp`) and its background colour (None:
    unbounded)."""
    if cameras_from_transforms(store, job_id):
        folder = download(store, job_id, INPUT, tmp / INPUT)
        points = given_camera_points(store, job_id)
        dataset = load_dataset(folder / TRANSFORMS, config.data, points)
        masked = images_have_alpha(Path(folder) / name for name in dataset.names)
    else:
        folder = tmp / "poses"
        for part in ("sparse/", "images/"):
            download(store, job_id, "poses", folder, under=part)
        dataset = load_dataset(folder, config.data)
        masked = False
    return dataset, (_BACKGROUNDS[config.data.background] if masked else None)


def say(report: TrainProgress) -> str:
    return (
        f"step {report.step}/{report.steps}  loss {report.loss:.4f}  "
        f"psnr {report.psnr:.1f} dB  {report.rays_per_s:,.0f} rays/s"
    )


def describe(dataset: Dataset, background) -> dict:
    return {
        "background": None if background is None else list(background),
        "transform": dataset.transform.to_dict(),
        "train": [dataset.names[i] for i in dataset.train],
        "heldout": [dataset.names[i] for i in dataset.test],
    }


def _render_heldout(store, job_id, config, dataset: Dataset, result, progress) -> dict[str, float]:
    """PSNR (dB) per held-out view; renders go to `field/heldout/<flattened name>.png`."""

    def render(camera):
        return render_image(result.params, result.specs, config.field, camera)

    return render_heldout(store, job_id, FOLDER, dataset, render, progress)


def render_heldout(
    store, job_id: str, folder: str, dataset: Dataset, render, progress, share=TRAIN_SHARE
) -> dict[str, float]:
    """PSNR (dB) per held-out view of `render(camera) -> {"rgb": [H, W, 3], ...}`; the renders
    go to `<folder>/heldout/<flattened name>.png`, progress from `share` to 1."""
    scores = {}
    for done, index in enumerate(dataset.test, start=1):
        rendered = render(dataset.cameras[index])
        name = dataset.names[index]
        scores[name] = psnr(rendered["rgb"], dataset.images[index])
        store.put_bytes(
            job_key(job_id, f"{folder}/heldout/{flat_stem(name)}.png"), png_bytes(rendered["rgb"])
        )
        fraction = share + (1 - share) * done / len(dataset.test)
        progress(fraction, f"held-out view {done}/{len(dataset.test)}: {scores[name]:.2f} dB")
    return scores


def flat_stem(name: str) -> str:
    """`images/view_000.jpg` -> `images_view_000`: unique among a dataset's names."""
    return Path(name).with_suffix("").as_posix().replace("/", "_")


def png_bytes(rgb: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)).save(buffer, "PNG")
    return buffer.getvalue()
