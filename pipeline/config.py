"""Typed configuration: one pydantic model per stage, composed into `ReconstructionConfig`.

A preset is a named set of overrides on one base (`ReconstructionConfig()`); any value can then be
overridden from a file (YAML or JSON, nested like the model) or from `key.path=value` strings
(the CLI's `--set`). Unknown keys and invalid values raise `ConfigError` naming the key and what
is allowed. Stages get a config model here when they land; `docs/architecture.md` lists them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pipeline.errors import ConfigError


class StrictModel(BaseModel):
    """Base of every config: unknown keys are errors, instances are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class IngestConfig(StrictModel):
    """Validating and normalising the uploaded photos."""

    min_images: int = Field(3, ge=2, description="fewer photos than this is an error")
    max_image_size: int = Field(
        1600, ge=64, description="longest side in pixels; larger photos are downscaled"
    )


class PosesConfig(StrictModel):
    """Structure from motion with pycolmap."""

    matcher: Literal["auto", "exhaustive", "sequential", "spatial"] = Field(
        "auto", description="'auto': exhaustive up to exhaustive_max_images, else sequential"
    )
    exhaustive_max_images: int = Field(150, ge=2)
    camera_mode: Literal["auto", "single", "per_image"] = Field(
        "auto", description="'auto': one shared camera if all photos match in size and EXIF"
    )
    sequential_overlap: int = Field(10, ge=1, description="neighbours matched by 'sequential'")
    max_num_features: int = Field(8192, ge=256, description="SIFT features per image")
    min_registered_fraction: float = Field(
        0.5, gt=0.0, le=1.0, description="fewer registered photos than this is an error"
    )
    num_threads: int = Field(-1, ge=-1, description="-1: all the CPUs the stage is given")
    points_for_given_cameras: bool = Field(
        True,
        description="photos of an unbounded scene that come with their cameras (a NeRF "
        "dataset without alpha): run SfM anyway for its sparse points, aligned to the given "
        "cameras, for the field's point loss",
    )


class DataConfig(StrictModel):
    """Turning posed photos into a training dataset."""

    holdout_every: int = Field(8, ge=0, description="every Nth image is held out; 0: none")
    downscale: float = Field(1.0, ge=1.0, description="divide the image size by this")
    background: Literal["white", "black"] = Field(
        "white", description="colour RGBA images are composited on"
    )


class HashGridConfig(StrictModel):
    """An Instant-NGP hash grid: L levels of 2^T entries of F features, N_min..N_max."""

    levels: int = Field(16, ge=1, le=32)
    log2_table_size: int = Field(19, ge=8, le=24)
    features: int = Field(2, ge=1, le=8)
    min_resolution: int = Field(16, ge=2)
    max_resolution: int = Field(2048, ge=2)


class TrainingConfig(StrictModel):
    """What every field's training loop reads (pipeline/field_training.py): the schedule, the
    batch, the optimiser, the ray range, checkpoints and progress."""

    steps: int = Field(25_000, ge=1, description="optimiser steps")
    batch_rays: int = Field(
        4096, ge=8, description="pixels per step, over all devices (each with its sub-rays)"
    )
    lr_init: float = Field(1e-2, gt=0)
    lr_final: float = Field(1e-4, gt=0)
    warmup_steps: int = Field(500, ge=0)
    grad_clip: float = Field(1.0, gt=0, description="global gradient-norm clip")
    adam_eps: float = Field(
        1e-15,
        gt=0,
        description="Adam's epsilon; 1e-15 as Instant-NGP, so rarely touched hash entries move",
    )
    near: float = Field(0.05, gt=0, description="ray start, normalised units")
    far: float = Field(1000.0, gt=0, description="ray end, normalised units")
    checkpoint_every: int = Field(2000, ge=1)
    log_every: int = Field(100, ge=1)
    render_chunk: int = Field(4096, ge=64, description="rays per chunk when rendering images")

    @model_validator(mode="after")
    def _range_is_ordered(self) -> TrainingConfig:
        if self.near >= self.far:
            raise ValueError(f"near ({self.near}) must be less than far ({self.far})")
        return self


class FieldConfig(TrainingConfig):
    """BakedSDF's SDF field and its training (methods.md, "BakedSDF 1. Field")."""

    grid: HashGridConfig = HashGridConfig()
    proposal_grid: HashGridConfig = HashGridConfig(
        levels=8, log2_table_size=16, features=2, min_resolution=16, max_resolution=256
    )
    hidden: int = Field(64, ge=8, description="width of the SDF MLP")
    depth: int = Field(2, ge=1, description="hidden layers of the SDF MLP")
    bottleneck: int = Field(15, ge=1, description="geometry feature fed to the colour MLPs")
    proposal_samples: tuple[int, ...] = Field(
        (64, 32), min_length=1, description="bins per proposal level"
    )
    final_samples: int = Field(32, ge=2)
    beta_0: float = Field(0.1, gt=0)
    beta_1: tuple[float, ...] = Field(
        (0.015, 0.003, 0.001),
        min_length=2,
        description="final beta per proposal level, then the field",
    )
    init_radius: float = Field(0.5, gt=0, lt=2, description="starting ball, contracted units")
    init_shell_radius: float = Field(
        1.9, gt=0, lt=2, description="unbounded scenes: starting far dome, contracted units"
    )
    eikonal_weight: float = Field(0.1, ge=0)
    eikonal_points: int = Field(
        1024, ge=0, description="random points per step for the eikonal loss"
    )
    interlevel_weight: float = Field(1.0, ge=0)
    point_weight: float = Field(
        1.0,
        ge=0,
        description="weight of mean |f| at the poses stage's sparse SfM points (0: off); "
        "what lets an unbounded scene's field find the ground outside its starting ball",
    )
    point_samples: int = Field(1024, ge=1, description="SfM points per step for the point loss")
    point_shape_grid: int = Field(
        128,
        ge=0,
        description="unbounded scenes: > 0 starts the field as the SfM points' neighbourhood "
        "inside the unit ball (sampled on a grid of this many points per axis) instead of the "
        "ball; 0: the ball",
    )
    point_shape_radius: float = Field(
        0.03, gt=0, description="the starting shape's distance from the points, contracted units"
    )
    processes: int = Field(
        1,
        ge=1,
        description="training processes, one per machine, joining jax.distributed: above 1 "
        "the field stage trains on a gang of Ray actors (workers/field_gang.py)",
    )

    @model_validator(mode="after")
    def _levels_agree(self) -> FieldConfig:
        if len(self.beta_1) != len(self.proposal_samples) + 1:
            raise ValueError(
                f"beta_1 needs one value per proposal level plus one for the field: "
                f"{len(self.proposal_samples) + 1}, got {len(self.beta_1)}"
            )
        return self


class ProposalConfig(TrainingConfig):
    """BOG's first stage: a Zip-NeRF-style density field trained to convergence, whose proposal
    levels then place the opacity field's samples (methods.md, "Binary Opacity Grids 1")."""

    grid: HashGridConfig = HashGridConfig()
    proposal_grid: HashGridConfig = HashGridConfig(
        levels=8, log2_table_size=16, features=2, min_resolution=16, max_resolution=256
    )
    hidden: int = Field(64, ge=8, description="width of the density MLP")
    depth: int = Field(2, ge=1, description="hidden layers of the density MLP")
    bottleneck: int = Field(15, ge=1, description="feature fed to the colour MLP")
    proposal_samples: tuple[int, ...] = Field(
        (64, 32), min_length=1, description="bins per proposal level"
    )
    final_samples: int = Field(32, ge=2)
    blur_radii: tuple[float, ...] = Field(
        (0.03, 0.003),
        min_length=1,
        description="Zip-NeRF's proposal-loss box half-widths in s, one per proposal level",
    )
    interlevel_weight: float = Field(1.0, ge=0)
    distortion_weight: float = Field(
        0.01, ge=0, description="mip-NeRF 360's distortion loss on the final weights (in s)"
    )
    grid_decay: float = Field(
        0.1, ge=0, description="Zip-NeRF's normalised weight decay of the hash tables"
    )

    @model_validator(mode="after")
    def _radii_agree(self) -> ProposalConfig:
        if len(self.blur_radii) != len(self.proposal_samples):
            raise ValueError(
                f"blur_radii needs one value per proposal level: "
                f"{len(self.proposal_samples)}, got {len(self.blur_radii)}"
            )
        return self


class OpacityFieldConfig(TrainingConfig):
    """BOG's opacity grid and its training (methods.md, "Binary Opacity Grids 1-3").

    `batch_rays` counts pixels; each is rendered as `subrays` sub-rays.
    """

    resolution: int = Field(
        2048, ge=16, le=16384, description="voxels per axis of the grid over [-2, 2]^3 (paper 8192)"
    )
    start: Literal["proposal", "fresh"] = Field(
        "proposal",
        description="'proposal': start from the proposal stage's trained density field (the "
        "grid has its architecture, `proposal.grid` and MLP); 'fresh': from a new one",
    )
    intervals: int = Field(
        32, ge=2, description="intervals the frozen proposal levels hand over per sub-ray"
    )
    voxels_per_interval: int = Field(
        4, ge=1, le=32, description="voxels traversed exactly inside each interval"
    )
    distortion_weight: float = Field(
        0.01, ge=0, description="mip-NeRF 360's distortion loss (compacts weight along rays)"
    )
    segment_budget: float | None = Field(
        None,
        gt=0,
        le=1,
        description="share of a step's voxel segments the grid is evaluated at, the valid ones "
        "compacted; unset: measured on the training rays before the first step",
    )
    subrays: int = Field(16, ge=1, description="training sub-rays per pixel, a square number")
    eval_subrays: int = Field(16, ge=1, description="sub-rays per pixel of held-out renders")
    opacity_gain: float = Field(
        64.0,
        gt=0,
        description="a voxel's alpha is 1 - exp(-gain * sigma * voxel length): its density "
        "integrated over `gain` voxel lengths, so that the proposal's surfaces start opaque",
    )
    random_background: bool = Field(
        True,
        description="unbounded scenes: composite each training pixel (all its sub-rays) over "
        "a random colour, so that only opaque surfaces fit the photos",
    )
    entropy_weight: float = Field(0.1, ge=0, description="weight of the mean binary entropy")
    entropy_start: float = Field(
        0.25, ge=0, le=1, description="training fraction before the entropy loss starts"
    )
    entropy_ramp: float = Field(
        0.25, ge=0, le=1, description="training fraction over which its weight rises to full"
    )

    @model_validator(mode="after")
    def _square_subrays(self) -> OpacityFieldConfig:
        for name in ("subrays", "eval_subrays"):
            count = getattr(self, name)
            if round(count**0.5) ** 2 != count:
                raise ValueError(f"{name} must be a square number (4 x 4 = 16), got {count}")
        return self


class MeshConfig(StrictModel):
    """Baking the field into a mesh: the grid, the visibility mask, region growing."""

    resolution: int = Field(1024, ge=16, le=16384, description="grid points per axis in [-2, 2]^3")
    block_cells: int = Field(64, ge=8, le=256, description="cells per block edge")
    sub_cells: int = Field(8, ge=2, le=64, description="cells per sub-block edge (skipping)")
    lipschitz: float = Field(
        2.0, ge=1.0, description="bound on |grad f| that decides which (sub-)blocks to skip"
    )
    iso_level: float = Field(0.001, description="the SDF's iso-value for marching cubes")
    visibility_mask: bool = Field(
        True,
        description="mesh only the cells training rays see (BakedSDF); false: every cell of the "
        "evaluated blocks, the ablation that keeps hidden surfaces and floaters",
    )
    visibility_threshold: float = Field(
        0.005,
        gt=0.0,
        lt=1.0,
        description="a cell is seen if a training ray's weight there exceeds this",
    )
    visibility_stride: int = Field(
        1, ge=1, description="every Nth pixel per axis of each training view renders the mask"
    )
    region_growing_iterations: int = Field(32, ge=0, le=256)


class SimplifyConfig(StrictModel):
    """Post-processing of the baked mesh: quadric decimation, camera culling, vertex order.

    BakedSDF only reorders; BOG decimates, then culls (in that order: simplifiers are not robust
    to the holes culling makes), then reorders.
    """

    ratio: float | None = Field(
        None, gt=0.0, le=1.0, description="fraction of faces to keep; none: no decimation"
    )
    target_faces: int | None = Field(
        None, ge=1, description="face count to decimate to (overrides ratio)"
    )
    chunk_faces: int = Field(
        1_000_000, ge=10_000, description="larger meshes are decimated in chunks on Ray"
    )
    cull: bool = Field(False, description="drop faces no training camera sees")
    cull_rings: int = Field(
        1, ge=0, le=8, description="one-ring dilations of the seen faces kept by culling"
    )


class FusionConfig(StrictModel):
    """BOG's volumetric fusion (BOG 4): each training view's surface depth from the opacity
    grid (where a ray's accumulated opacity passes `surface_opacity`: on a binary grid, its
    first opaque voxel), fused into a truncated signed distance
    on an R^3 grid in contracted space (pipeline/volumetric_fusion.py), then marching cubes."""

    resolution: int = Field(1024, ge=16, le=16384, description="grid points per axis in [-2, 2]^3")
    block_cells: int = Field(8, ge=4, le=64, description="cells per sparse-storage block edge")
    truncation_voxels: float = Field(3.0, gt=0.0, description="the truncation band, in voxels")
    weighting: Literal["constant", "linear"] = Field(
        "linear", description="band vote weight: linear falls to 0 behind the surface"
    )
    carve_fraction: float = Field(
        0.5, gt=0.0, le=1.0, description="share of a voxel's votes that must see through it"
    )
    carve_min_views: int = Field(2, ge=1, description="views that must see through a voxel")
    surface_opacity: float = Field(
        0.5,
        gt=0.0,
        lt=1.0,
        description="a ray's surface: its accumulated opacity passes this",
    )
    views_per_task: int = Field(4, ge=1, description="depth maps rendered per Ray task")


class AppearanceConfig(StrictModel):
    """Fitting the real-time appearance to the training photos (BakedSDF 3-4, BOG 6).

    `model`: `vertex` is BakedSDF's per-vertex diffuse + SG lobes; `triplane` is BOG's volume
    texture, triplanes plus a low-resolution voxel grid sampled at the surface point. Left
    unset, each method takes its own (bakedsdf: vertex, bog: triplane).
    """

    model: Literal["vertex", "triplane"] | None = Field(
        None, description="appearance model; none: the method's own"
    )
    triplane_resolution: int = Field(
        512, ge=8, le=4096, description="texels per side of each triplane over [-2, 2]^2"
    )
    voxel_resolution: int = Field(
        64, ge=4, le=512, description="texels per side of the voxel grid over [-2, 2]^3"
    )
    parameterisation: Literal["vertices", "hash_grid"] = Field(
        "vertices",
        description="model A's attributes: stored per vertex, or predicted at each vertex by "
        "a hash grid and a small MLP (BakedSDF's choice for meshes of hundreds of millions of "
        "vertices: the trained state grows with the grid, not the mesh); exported per vertex "
        "either way",
    )
    hash_grid: HashGridConfig = HashGridConfig(
        levels=18, log2_table_size=21, features=2, min_resolution=16, max_resolution=8192
    )
    hash_hidden: int = Field(64, ge=8, description="width of the hash grid's decoder MLP")
    hash_init_steps: int = Field(
        500,
        ge=0,
        description="hash_grid: steps fitting the grid to the field's vertex colours first",
    )
    steps: int = Field(20_000, ge=1, description="optimiser steps (BakedSDF: 150,000)")
    batch_pixels: int = Field(
        16_384, ge=64, description="training pixels per step, over all devices"
    )
    lr_init: float = Field(1e-2, gt=0, description="log-linear decay from here ...")
    lr_final: float = Field(1e-4, gt=0, description="... to here at the last step")
    weight_decay: float = Field(0.1, ge=0, description="decoupled (AdamW) weight decay")
    log_every: int = Field(500, ge=1)


class ReconstructionConfig(StrictModel):
    """Everything a reconstruction job needs; `preset` records which preset it came from."""

    method: Literal["bakedsdf", "bog"] = "bakedsdf"
    preset: str = "standard"
    seed: int = 0
    ingest: IngestConfig = IngestConfig()
    poses: PosesConfig = PosesConfig()
    data: DataConfig = DataConfig()
    field: FieldConfig = FieldConfig()
    proposal: ProposalConfig = ProposalConfig()
    opacity_field: OpacityFieldConfig = OpacityFieldConfig()
    mesh: MeshConfig = MeshConfig()
    fusion: FusionConfig = FusionConfig()
    simplify: SimplifyConfig = SimplifyConfig()
    appearance: AppearanceConfig = AppearanceConfig()

    def appearance_model(self) -> str:
        """The appearance model this job fits: the configured one, else the method's own."""
        if self.appearance.model is not None:
            return self.appearance.model
        return "triplane" if self.method == "bog" else "vertex"

    @model_validator(mode="after")
    def _hash_grid_needs_vertices(self) -> ReconstructionConfig:
        if self.appearance.parameterisation == "hash_grid" and self.appearance_model() != "vertex":
            raise ValueError(
                "appearance.parameterisation=hash_grid predicts the per-vertex model's "
                f"attributes, but this job fits the {self.appearance_model()!r} model: set "
                "appearance.model=vertex, or leave appearance.parameterisation at 'vertices'"
            )
        return self


# Each preset is a set of overrides on the base config (design.md, "Presets").
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {
        "ingest": {"max_image_size": 320},
        "poses": {"max_num_features": 2048},
        "data": {"downscale": 2.0},
        "field": {
            "steps": 300,
            "batch_rays": 512,
            "warmup_steps": 20,
            "grid": {"levels": 4, "log2_table_size": 14, "features": 4, "max_resolution": 128},
            "proposal_grid": {"levels": 4, "log2_table_size": 12, "max_resolution": 64},
            "proposal_samples": (24,),
            "final_samples": 12,
            "beta_1": (0.01, 0.003),
            "eikonal_points": 256,
            "log_every": 50,
        },
        "proposal": {
            "steps": 300,
            "batch_rays": 512,
            "warmup_steps": 20,
            # Zip-NeRF's regularisers were measured at preview only. In a 120-step proposal on
            # the test sphere, with them, the BOG job's fused sphere came out at radius 0.22
            # instead of 0.5 (tests/workers/test_bog_job.py): tiny keeps them off.
            "distortion_weight": 0.0,
            "grid_decay": 0.0,
            "grid": {"levels": 4, "log2_table_size": 14, "features": 4, "max_resolution": 128},
            "proposal_grid": {"levels": 4, "log2_table_size": 12, "max_resolution": 64},
            "proposal_samples": (24,),
            "final_samples": 12,
            "blur_radii": (0.03,),
            "log_every": 50,
        },
        "opacity_field": {
            "steps": 300,
            "batch_rays": 64,
            "warmup_steps": 20,
            "resolution": 128,
            "intervals": 16,
            "eval_subrays": 4,
            "log_every": 50,
        },
        "mesh": {"resolution": 128, "block_cells": 32, "visibility_stride": 2},
        "fusion": {"resolution": 256},
        "appearance": {
            "steps": 300,
            "batch_pixels": 4096,
            "log_every": 50,
            "triplane_resolution": 128,
            "voxel_resolution": 32,
            "hash_grid": {"levels": 8, "log2_table_size": 15, "max_resolution": 512},
            "hash_init_steps": 100,
        },
    },
    "preview": {
        "ingest": {"max_image_size": 800},
        "poses": {"max_num_features": 4096},
        "data": {"downscale": 2.0},
        # 3000 steps of 512 rays: the demo's field in ~8 min on 2 CPU cores with 24 final
        # samples (issue 10's 15-minute demo; not re-timed at 32). Twice the updates of 1500
        # steps of 1024 rays in the same time, +0.8 dB held out on the sample; the per-step
        # eikonal and SfM points halve with the batch. A final beta of 0.006 (paper 0.001),
        # eikonal weight 0.03 (paper 0.1) and 32 final samples: at 3000 steps the paper's
        # sharp, metric field is not reached and pulling towards it only slows the fit; on
        # lego 25.69 against 23.96 dB held out. See docs/architecture.md, "Preview's field"
        # and "Preview's beta and eikonal weight".
        "field": {
            "steps": 3000,
            "batch_rays": 512,
            "warmup_steps": 200,
            "checkpoint_every": 1000,
            "eikonal_points": 512,
            "point_samples": 512,
            "grid": {"levels": 8, "log2_table_size": 17, "features": 4, "max_resolution": 512},
            "proposal_grid": {"levels": 6, "log2_table_size": 15, "max_resolution": 128},
            "proposal_samples": (64,),
            "final_samples": 32,
            "beta_1": (0.01, 0.006),
            "eikonal_weight": 0.03,
        },
        "proposal": {
            "steps": 2000,
            "batch_rays": 1024,
            "warmup_steps": 100,
            "grid": {"levels": 8, "log2_table_size": 17, "features": 4, "max_resolution": 512},
            "proposal_grid": {"levels": 6, "log2_table_size": 15, "max_resolution": 128},
            "proposal_samples": (64,),
            "final_samples": 32,
            "blur_radii": (0.03,),
        },
        # 1024 pixels x 4 sub-rays a step, not the paper's 16: at this budget (2000 steps,
        # 0.28 of the sample's pixels seen at 256 a step) supervision is worth more than
        # anti-aliasing. On the true-pose sample, against 256 x 16 (the same sub-rays a step):
        # 22.86 against 22.23 dB held out, thin recall 0.258 against 0.180 (BakedSDF: 0.226).
        # See docs/architecture.md, "Scoring geometry".
        "opacity_field": {
            "steps": 2000,
            "batch_rays": 1024,
            "subrays": 4,
            "warmup_steps": 100,
            "resolution": 512,
            "eval_subrays": 4,
        },
        "mesh": {"resolution": 512, "visibility_stride": 2},
        "fusion": {"resolution": 512},
        "appearance": {
            "steps": 3000,
            "batch_pixels": 8192,
            "triplane_resolution": 256,
            "voxel_resolution": 32,
            "hash_grid": {"levels": 12, "log2_table_size": 18, "max_resolution": 2048},
        },
    },
    "standard": {},
    "paper": {
        "ingest": {"max_image_size": 1920},
        "poses": {"max_num_features": 16384},
        # Zip-NeRF's hash grid (BOG's opacity grid is its field): 2^21 entries, N_max 8192;
        # BOG's R = 8192.
        "proposal": {
            "grid": {"log2_table_size": 21, "max_resolution": 8192},
            "proposal_samples": (64, 64),
        },
        "opacity_field": {
            "resolution": 8192,
            "intervals": 64,
        },
        # BakedSDF starts from a sphere; Kiln's start from the SfM points is for short budgets.
        "field": {"point_shape_grid": 0},
        "mesh": {"resolution": 2048},
        "fusion": {"resolution": 8192},
        "appearance": {
            "steps": 150_000,
            "lr_init": 1e-3,
            "lr_final": 1e-5,
            "triplane_resolution": 2048,
            "voxel_resolution": 256,
        },
    },
}


# What a method changes on top of any preset, before the user's own overrides (BOG 5: BOG's
# dense fused mesh is decimated, then culled to what the training cameras see).
METHOD_DEFAULTS: dict[str, dict[str, Any]] = {
    "bakedsdf": {},
    "bog": {"simplify": {"ratio": 0.25, "cull": True}},
}


def preset(name: str) -> ReconstructionConfig:
    """The named preset's config."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}")
    return apply_overrides(ReconstructionConfig(preset=name), PRESETS[name])


def apply_overrides(
    config: ReconstructionConfig, overrides: dict[str, Any]
) -> ReconstructionConfig:
    """A new config with nested `overrides` merged in, validated as a whole."""
    _check_keys(ReconstructionConfig, overrides, prefix="")
    merged = _deep_merge(config.model_dump(), overrides)
    try:
        return ReconstructionConfig.model_validate(merged)
    except ValidationError as err:
        raise ConfigError(_describe(err)) from None


def parse_assignment(text: str) -> dict[str, Any]:
    """`"poses.matcher=exhaustive"` to `{"poses": {"matcher": "exhaustive"}}`.

    The value is read as a YAML scalar or list, so `2000`, `0.5`, `true` and `[1, 2]` get types.
    """
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {text!r} must look like key.path=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    nested: dict[str, Any] = {}
    node = nested
    parts = key.strip().split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return nested


def load_file(path: Path) -> dict[str, Any]:
    """Nested overrides from a YAML or JSON file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"cannot read config file {path}: {err.strerror}") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as err:
        kind = path.suffix[1:] or "YAML"
        raise ConfigError(f"config file {path} is not valid {kind}: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping of keys to values")
    return data


def resolve(
    preset_name: str = "standard",
    *,
    method: str | None = None,
    file: Path | None = None,
    assignments: list[str] = (),
) -> ReconstructionConfig:
    """Preset, then the method's defaults (METHOD_DEFAULTS), then file, then `key.path=value`
    assignments, then the method: later ones win.

    A file may name its own `preset`; the explicit `preset_name` argument is used otherwise.
    """
    file_overrides = load_file(file) if file else {}
    config = preset(file_overrides.pop("preset", preset_name))
    overrides = file_overrides
    for assignment in assignments:
        overrides = _deep_merge(overrides, parse_assignment(assignment))
    if method is not None:
        overrides = _deep_merge(overrides, {"method": method})
    chosen = overrides.get("method", config.method)
    overrides = _deep_merge(METHOD_DEFAULTS.get(chosen, {}), overrides)
    # Validated once, as a whole: keys that must agree (beta_1 and proposal_samples) can be
    # changed together by separate assignments.
    return apply_overrides(config, overrides)


def _check_keys(model: type[BaseModel], overrides: dict[str, Any], prefix: str) -> None:
    for key, value in overrides.items():
        fields = model.model_fields
        if key not in fields:
            where = prefix.rstrip(".") or "the config"
            raise ConfigError(
                f"unknown config key {prefix + key!r}; {where} has: {', '.join(fields)}"
            )
        annotation = fields[key].annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            if not isinstance(value, dict):
                raise ConfigError(
                    f"config key {prefix + key!r} is a section; set one of its keys, e.g. "
                    f"{prefix + key}.{next(iter(annotation.model_fields))}=..."
                )
            _check_keys(annotation, value, prefix=f"{prefix}{key}.")


def _deep_merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _describe(err: ValidationError) -> str:
    problems = []
    for item in err.errors():
        key = ".".join(str(part) for part in item["loc"])
        given = item.get("input")
        shown = "" if isinstance(given, dict) else f" (got {given!r})"
        problems.append(f"{key}: {item['msg']}{shown}")
    return "invalid config: " + "; ".join(problems)
