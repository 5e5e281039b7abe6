"""Each method's stage graph (design.md's stage table), and what a finished job holds.

`METHODS` lists every stage of a method in an order where each follows what it needs; the
built ones carry their function (workers/stages/). A stage whose `run` is None is not built
yet: the driver lists it as such and runs nothing that needs it. To add a stage, write
`workers/stages/<name>.py` with `run(store, job_id, config, progress) -> figures` and put it
in the graphs below in place of its `None`.
"""

from __future__ import annotations

from pipeline.errors import ConfigError
from workers.stages import (
    appearance,
    evaluate,
    export,
    field,
    fusion,
    grid,
    ingest,
    mesh,
    opacity_field,
    poses,
    proposal,
    simplify,
    surface_depths,
)
from workers.stages.base import Stage


def _field_processes(config) -> int:
    return config.field.processes


def _later_stages() -> tuple[Stage, ...]:
    """simplify .. evaluate: the same stages for both methods (the config picks the appearance
    model, and BOG's simplification decimates and culls: pipeline/config.METHOD_DEFAULTS)."""
    return (
        # Fans out Ray tasks of its own (decimation chunks, culling views).
        Stage(
            "simplify",
            simplify.run,
            needs=("mesh", "ingest", "poses"),
            config_sections=("data", "simplify"),
        ),
        # One CPU, not the node's: it fans out rasterisation tasks before it fits on its device.
        Stage(
            "appearance",
            appearance.run,
            needs=("simplify", "field", "ingest", "poses"),
            config_sections=("method", "appearance", "data", "seed"),
            gpus=True,
        ),
        Stage("export", export.run, needs=("simplify", "appearance", "field")),
        Stage(
            "evaluate",
            evaluate.run,
            needs=("export", "appearance", "simplify", "field", "ingest", "poses"),
            config_sections=("data",),
        ),
    )


_INGEST = Stage(
    "ingest", ingest.run, needs=(ingest.UPLOAD,), folder=ingest.INPUT, config_sections=("ingest",)
)
_POSES = Stage("poses", poses.run, needs=("ingest",), config_sections=("poses", "seed"), cpus=None)

METHODS: dict[str, tuple[Stage, ...]] = {
    "bakedsdf": (
        _INGEST,
        _POSES,
        Stage(
            "field",
            field.run,
            needs=("ingest", "poses"),
            config_sections=("method", "data", "field", "seed"),
            cpus=None,
            gpus=True,
            gang=_field_processes,
        ),
        # Both fan out Ray tasks of their own; the stage task itself mostly waits on them, so it
        # holds no CPU (on a 2-CPU node one held CPU would halve the fan-out).
        Stage(
            "grid",
            grid.run,
            needs=("field", "ingest", "poses"),
            config_sections=("data", "field", "mesh"),
            cpus=0,
        ),
        Stage("mesh", mesh.run, needs=("grid",), config_sections=("mesh",), cpus=0),
        *_later_stages(),
    ),
    "bog": (
        _INGEST,
        _POSES,
        # The Zip-NeRF-style density field whose proposal levels the opacity grid samples with.
        Stage(
            "proposal",
            proposal.run,
            needs=("ingest", "poses"),
            config_sections=("data", "proposal", "seed"),
            cpus=None,
            gpus=True,
        ),
        # The opacity grid, in the same `field/` folder BakedSDF's field uses (a job has one
        # method); `method` is among its sections so a method change re-runs it.
        Stage(
            "field",
            opacity_field.run,
            needs=("proposal", "ingest", "poses"),
            config_sections=("method", "data", "proposal", "opacity_field", "seed"),
            cpus=None,
            gpus=True,
        ),
        # Each training view's surface in the opacity grid, as Ray tasks by views; then their
        # volumetric fusion (BOG 4), as Ray tasks by blocks. Like BakedSDF's, they hold no CPU.
        Stage(
            "grid",
            surface_depths.run,
            needs=("field", "proposal", "ingest", "poses"),
            config_sections=("data", "proposal", "opacity_field", "fusion"),
            cpus=0,
        ),
        Stage("mesh", fusion.run, needs=("grid",), config_sections=("fusion",), cpus=0),
        *_later_stages(),
    ),
}

# What a finished job holds, and the stage that writes it (keys relative to the job).
PRODUCTS: tuple[tuple[str, str], ...] = (
    ("mesh/", "mesh"),
    ("simplify/mesh.ply", "simplify"),
    ("export/scene.glb.gz", "export"),
    ("report/metrics.json", "evaluate"),
)


def method_stages(method: str) -> tuple[Stage, ...]:
    """The stage graph of `method`, in an order where every stage follows what it needs."""
    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; choose one of: {', '.join(METHODS)}")
    return METHODS[method]
