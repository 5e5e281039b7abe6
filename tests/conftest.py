"""Shared fixtures.

`KILN_DATASETS` points at a folder of datasets (CI: ../shared/datasets, holding NeRF-synthetic
lego). Tests that need one skip cleanly when it is unset, and fail under CI=true, where a missing
dataset is a broken set-up, not a reason to skip.
"""

import os
from pathlib import Path
from typing import NoReturn

import pytest


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def unavailable(message: str) -> NoReturn:
    """Something a test needs is missing (a dataset, a tool, a server): skip, saying what; under
    CI=true fail instead, since there a missing part is a broken set-up."""
    if _in_ci():
        pytest.fail(message + "; CI must provide it")
    pytest.skip(message)


@pytest.fixture(scope="session")
def lego_dir() -> Path:
    root = os.environ.get("KILN_DATASETS")
    path = Path(root) / "lego" if root else None
    if path is None or not (path / "transforms_train.json").exists():
        unavailable(f"NeRF-synthetic lego not found (KILN_DATASETS={root!r})")
    return path
