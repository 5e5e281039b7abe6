"""BOG's proposal stage as a job stage: posed images -> `proposal/` (a Zip-NeRF-style field).

Trains `pipeline.density_training` on the train split (checkpoints in `proposal/checkpoints/`,
resumed after a lost worker). Its proposal levels are what the BOG field stage samples with.
Writes:
  proposal/params.npz     the trained parameters ({"field", "proposals"}, with the step)
  proposal/field.json     background, the scene transform, the train and held-out names
  proposal/heldout/*.png  renders of the held-out views (BOG Table 9's "Zip-NeRF" row)
Figures: steps, resumed_from, train_psnr, heldout_psnr (dB; null without held-out views),
per-view PSNR, rays_per_s.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import jax
import numpy as np

from pipeline.checkpoints import from_bytes, to_bytes
from pipeline.config import ReconstructionConfig
from pipeline.density_training import (
    build_density_specs,
    init_density_params,
    render_density_image,
    train_density_field,
)
from pipeline.ray_batches import pixel_set
from workers.artifact_store import ArtifactStore
from workers.stage_manifest import SCRATCH, job_key
from workers.stages.field import (
    TRAIN_SHARE,
    StoreCheckpoints,
    describe,
    load_job_dataset,
    render_heldout,
    say,
)

FOLDER = "proposal"


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    """Train the density field and its proposal levels, render the held-out views."""
    with tempfile.TemporaryDirectory(prefix="kiln-proposal-") as tmp:
        dataset, background = load_job_dataset(store, job_id, config, Path(tmp))
    images, cameras = dataset.subset(dataset.train)
    result = train_density_field(
        pixel_set(images, cameras),
        config.proposal,
        background,
        seed=config.seed,
        progress=lambda report: progress(TRAIN_SHARE * report.step / report.steps, say(report)),
        checkpoints=StoreCheckpoints(store, job_key(job_id, f"{FOLDER}/{SCRATCH}")),
    )
    store.put_bytes(
        job_key(job_id, f"{FOLDER}/params.npz"), to_bytes(result.params, config.proposal.steps)
    )
    store.put_json(job_key(job_id, f"{FOLDER}/field.json"), describe(dataset, background))

    def render(camera):
        return render_density_image(result.params, result.specs, config.proposal, camera)

    heldout = render_heldout(store, job_id, FOLDER, dataset, render, progress)
    history = result.history
    return {
        "steps": config.proposal.steps,
        "resumed_from": result.resumed_from,
        "train_psnr": history[-1].psnr if history else None,
        "heldout_psnr": float(np.mean(list(heldout.values()))) if heldout else None,
        "heldout_psnr_per_view": heldout,
        "rays_per_s": float(np.mean([h.rays_per_s for h in history])) if history else None,
    }


def load_proposal(store: ArtifactStore, job_id: str, config: ReconstructionConfig) -> dict:
    """The trained {"field", "proposals"} parameters the proposal stage wrote."""
    description = store.get_json(job_key(job_id, f"{FOLDER}/field.json"))
    background = description["background"]
    specs = build_density_specs(config.proposal, None if background is None else tuple(background))
    template = init_density_params(jax.random.PRNGKey(0), specs)
    _, params = from_bytes(template, store.get_bytes(job_key(job_id, f"{FOLDER}/params.npz")))
    return params
