"""Bounded fan-out of Ray tasks: submit one task per call, at most N in flight (ray.wait)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import ray


def default_in_flight() -> int:
    """Two tasks per CPU of the cluster: workers never wait, memory stays bounded."""
    return 2 * max(1, int(ray.cluster_resources().get("CPU", 1)))


def fan_out(
    calls: Iterable,
    submit: Callable[[Any], ray.ObjectRef],
    on_result: Callable[[Any, Any], None],
    max_in_flight: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> None:
    """Submit `submit(call)` for each call, at most `max_in_flight` pending, and hand
    `on_result(call, result)` each result as it arrives (in completion order)."""
    calls = list(calls)
    limit = max_in_flight or default_in_flight()
    pending: dict = {}
    done = 0

    def collect_one() -> None:
        nonlocal done
        (ref,), _ = ray.wait(list(pending), num_returns=1)
        on_result(pending.pop(ref), ray.get(ref))
        done += 1
        if progress:
            progress(done, len(calls))

    for call in calls:
        if len(pending) >= limit:
            collect_one()
        pending[submit(call)] = call
    while pending:
        collect_one()
