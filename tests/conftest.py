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


@pytest.fixture(scope="session")
def chromium_executable() -> str:
    """Headless Chromium for the viewer's and the dashboard's tests (make install installs
    Debian's `chromium`)."""
    from workers.headless_chromium import find_chromium

    path = find_chromium()
    if path is None:
        unavailable("Chromium not found (make install installs Debian's chromium)")
    return path


@pytest.fixture(scope="session")
def shots_dir() -> Path:
    """Where tests save screenshots to look at: $KILN_SHOTS_DIR, else ./test-shots."""
    path = Path(os.environ.get("KILN_SHOTS_DIR", "test-shots"))
    path.mkdir(parents=True, exist_ok=True)
    return path
