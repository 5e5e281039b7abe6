"""BOG's field stage as a job stage: posed images and `proposal/` -> `field/` (opacity grid).

Trains `pipeline.opacity_training` on the train split behind the proposal stage's frozen
proposal levels, 16 sub-rays per pixel (checkpoints in `field/checkpoints/`). Writes:
  field/params.npz     the opacity grid's parameters (with the step)
  field/field.json     background, the scene transform, the train and held-out names
  field/heldout/*.png  supersampled renders of the held-out views (`eval_subrays` per pixel)
Figures: steps, resumed_from, train_psnr, heldout_psnr (dB), per-view PSNR, rays_per_s
(sub-rays), undecided_weight_share (of the held-out renders' composited weight, the share from
voxels with 0.05 < alpha < 0.95: how binary the opacities are), faint_weight_share (the share from
voxels with alpha <= 0.05: a fog of faint voxels, not binary either; binary opacities leave both
near 0).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import jax
import numpy as np

from pipeline.checkpoints import from_bytes, to_bytes
from pipeline.config import ReconstructionConfig
from pipeline.opacity_field import init_opacity_field
from pipeline.opacity_rendering import OpacitySpecs
from pipeline.opacity_training import (
    build_opacity_specs,
    render_opacity_image,
    train_opacity_field,
)
from pipeline.ray_batches import pixel_set
from workers.artifact_store import ArtifactStore
from workers.stage_manifest import SCRATCH, job_key
from workers.stages.field import (
    FOLDER,
    TRAIN_SHARE,
    StoreCheckpoints,
    describe,
    load_job_dataset,
    render_heldout,
    say,
)
from workers.stages.proposal import load_proposal


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    """Train the opacity grid, render the held-out views; returns the figures."""
    with tempfile.TemporaryDirectory(prefix="kiln-opacity-") as tmp:
        dataset, background = load_job_dataset(store, job_id, config, Path(tmp))
    proposal = load_proposal(store, job_id, config)
    images, cameras = dataset.subset(dataset.train)
    settings = config.opacity_field
    result = train_opacity_field(
        pixel_set(images, cameras),
        settings,
        config.proposal,
        proposal,
        background,
        seed=config.seed,
        progress=lambda report: progress(TRAIN_SHARE * report.step / report.steps, say(report)),
        checkpoints=StoreCheckpoints(store, job_key(job_id, f"{FOLDER}/{SCRATCH}")),
    )
    store.put_bytes(
        job_key(job_id, f"{FOLDER}/params.npz"), to_bytes(result.params, settings.steps)
    )
    store.put_json(job_key(job_id, f"{FOLDER}/field.json"), describe(dataset, background))
    weights = {"undecided": 0.0, "faint": 0.0, "acc": 0.0}

    def render(camera):
        out = render_opacity_image(result.params, proposal, result.specs, settings, camera)
        weights["undecided"] += float(out["undecided"].sum())
        weights["faint"] += float(out["faint"].sum())
        weights["acc"] += float(out["acc"].sum())
        return out

    heldout = render_heldout(store, job_id, FOLDER, dataset, render, progress)

    def share(part):
        return weights[part] / weights["acc"] if weights["acc"] else None

    history = result.history
    return {
        "steps": settings.steps,
        "resumed_from": result.resumed_from,
        "train_views": len(dataset.train),
        "heldout_views": len(dataset.test),
        "train_psnr": history[-1].psnr if history else None,
        "heldout_psnr": float(np.mean(list(heldout.values()))) if heldout else None,
        "heldout_psnr_per_view": heldout,
        "undecided_weight_share": share("undecided"),
        "faint_weight_share": share("faint"),
        "rays_per_s": float(np.mean([h.rays_per_s for h in history])) if history else None,
        "background": None if background is None else config.data.background,
    }


def load_opacity_field(
    store: ArtifactStore, job_id: str, config: ReconstructionConfig
) -> tuple[dict, dict, OpacitySpecs, dict]:
    """(params, frozen {"proposals"}, specs, field.json) of the job's trained opacity grid."""
    description = store.get_json(job_key(job_id, f"{FOLDER}/field.json"))
    background = description["background"]
    specs = build_opacity_specs(
        config.opacity_field, config.proposal, None if background is None else tuple(background)
    )
    template = init_opacity_field(jax.random.PRNGKey(0), specs.field)
    _, params = from_bytes(template, store.get_bytes(job_key(job_id, f"{FOLDER}/params.npz")))
    frozen = {"proposals": load_proposal(store, job_id, config)["proposals"]}
    return params, frozen, specs, description
