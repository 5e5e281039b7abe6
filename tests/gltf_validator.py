"""The Khronos glTF validator, for tests: `validate(path)` returns its report as a dict.

The validator is the npm package `gltf-validator` (pinned in the Makefile, installed under
.tools/ by `make test`), run by node through tests/tools/validate_gltf.mjs. `validate_or_skip`
skips a test where node or the package is missing, and fails it under CI=true, where a missing
validator is a broken set-up, not a reason to skip (tests/conftest.py).

A report: `issues` {numErrors, numWarnings, numInfos, numHints, messages: [{code, message,
severity (0 error, 1 warning, 2 info, 3 hint), pointer}]}, and `info` (counts of draw calls,
vertices, triangles, ...).
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

from tests.conftest import unavailable

RUNNER = Path(__file__).resolve().parent / "tools" / "validate_gltf.mjs"
_PACKAGE_MISSING = 3  # the runner's exit status when gltf-validator is not installed


class ValidatorMissing(RuntimeError):
    """node or the gltf-validator package is not installed."""


def validate(path: Path, timeout_s: float = 60.0) -> dict:
    """The validator's report on the .glb or .gltf at `path`."""
    node = shutil.which("node")
    if node is None:
        raise ValidatorMissing("node is not on PATH")
    done = subprocess.run(
        [node, str(RUNNER), str(path)], capture_output=True, text=True, timeout=timeout_s
    )
    if done.returncode == _PACKAGE_MISSING:
        raise ValidatorMissing(done.stderr.strip() + " (run `make test` to install it)")
    if done.returncode != 0:
        raise RuntimeError(f"validate_gltf.mjs exited {done.returncode}: {done.stderr.strip()}")
    return json.loads(done.stdout)


def validate_or_skip(path: Path) -> dict:
    """`validate(path)`, skipping the test where the validator is missing (failing under CI)."""
    try:
        return validate(path)
    except ValidatorMissing as missing:
        unavailable(f"glTF validator not available: {missing}")


def messages(report: dict, max_severity: int = 3) -> list[str]:
    """'severity code pointer: message' for each issue up to `max_severity`, for assertions."""
    names = {0: "error", 1: "warning", 2: "info", 3: "hint"}
    return [
        f"{names[m['severity']]} {m['code']} {m.get('pointer', '')}: {m['message']}"
        for m in report["issues"]["messages"]
        if m["severity"] <= max_severity
    ]
