"""Each method's stage names in graph order, importable without the stages themselves (which
load JAX and Ray): what the service checks a restart's `from_stage` against.
workers/stage_graph.py's graphs must list the same names (a test holds them together)."""

from __future__ import annotations

STAGE_NAMES: dict[str, tuple[str, ...]] = {
    "bakedsdf": (
        "ingest", "poses", "field", "grid", "mesh", "simplify", "appearance", "export", "evaluate",
    ),
    "bog": (
        "ingest", "poses", "proposal", "field", "grid", "mesh", "simplify", "appearance",
        "export", "evaluate",
    ),
}  # fmt: skip
