"""`Stage`: one stage of a method's graph, as the job driver sees it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pipeline.config import ReconstructionConfig
from workers.artifact_store import ArtifactStore

ProgressFn = Callable[[float, str], None]

# A figure a sharded stage returns about the Ray tasks it fanned out:
# {"tasks": int, "cpu_s": float, "peak_rss_bytes": int}; the driver adds it to the stage's row
# of the time table (and does not keep it among the figures).
SUBTASKS = "subtasks"
StageFn = Callable[[ArtifactStore, str, ReconstructionConfig, ProgressFn], dict[str, Any]]


@dataclass(frozen=True)
class Stage:
    """One stage of a method's graph.

    needs: stages whose outputs it reads (or `upload`, the job's input); they run first, and a
        change to their outputs makes this stage's outputs stale.
    config_sections: the top-level config values it reads; a change re-runs it.
    cpus: CPUs per task, or None for all of one node's (COLMAP's threads, JAX on CPU); 0 for a
        stage that fans out Ray tasks and mostly waits on them.
    gpus: one GPU per task where the cluster has GPUs.
    gang: for a stage that can train on a gang of Ray actors, how many processes a config asks
        for; above 1 the actors hold the CPUs and GPUs, and the stage task none.
    version: bump when the stage's outputs change meaning, so old ones are not reused.
    """

    name: str
    run: StageFn | None
    needs: tuple[str, ...] = ()
    folder: str = ""
    config_sections: tuple[str, ...] = ()
    cpus: int | None = 1
    gpus: bool = False
    gang: Callable[[ReconstructionConfig], int] | None = None
    version: int = 1

    def __post_init__(self):
        if not self.folder:
            object.__setattr__(self, "folder", self.name)

    @property
    def built(self) -> bool:
        return self.run is not None
