"""What a fan-out of Ray tasks cost: each task stamps its result with its seconds, pid and peak
RSS (`stamp`); the driver sums them (`TaskFigures`) into a stage's `subtasks` figure."""

from __future__ import annotations

import os
import resource
import time
from dataclasses import dataclass, field


@dataclass
class TaskFigures:
    """Summed over a fan-out: tasks, task seconds, points evaluated; peak RSS by worker pid."""

    tasks: int = 0
    task_seconds: float = 0.0
    points_evaluated: int = 0
    peak_rss: dict[int, int] = field(default_factory=dict)

    def add(self, result: dict) -> None:
        self.tasks += 1
        self.task_seconds += result["seconds"]
        self.points_evaluated += result.get("points", 0)
        pid = result["pid"]
        self.peak_rss[pid] = max(self.peak_rss.get(pid, 0), result["peak_rss"])

    def subtasks(self, *others: TaskFigures) -> dict:
        """The stage's `subtasks` figure (workers/stages/base.py), with other fan-outs'."""
        every = (self, *others)
        return {
            "tasks": sum(f.tasks for f in every),
            "cpu_s": sum(f.task_seconds for f in every),
            "peak_rss_bytes": max(max(f.peak_rss.values(), default=0) for f in every),
        }


def stamp(start: float, **out) -> dict:
    """`out` plus the task's seconds since `start` (perf_counter), pid and peak RSS."""
    return out | {
        "seconds": time.perf_counter() - start,
        "pid": os.getpid(),
        "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    }
