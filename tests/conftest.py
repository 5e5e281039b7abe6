"""Shared fixtures.

`KILN_DATASETS` points at a folder of datasets (CI: ../shared/datasets, holding NeRF-synthetic
lego). Tests that need one skip cleanly when it is unset, and fail under CI=true, where a missing
dataset is a broken set-up, not a reason to skip.
"""

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import NoReturn

import pytest
from moto.server import ThreadedMotoServer

from workers import compile_cache

# The longest modules (whole jobs, multi-process training, COLMAP on lego), longest first. They
# are collected first so that `make test`'s processes (pytest-xdist, a module each at a time)
# start them early and finish on short modules, instead of one process running a whole-job
# module alone at the end.
LONGEST_FIRST = (
    "tests/workers/test_job_driver.py",
    "tests/workers/test_bog_job.py",
    "tests/services/test_end_to_end.py",
    "tests/workers/test_field_gang.py",
    "tests/services/test_cli_reconstruct.py",
    "tests/services/test_cluster_drivers.py",
    "tests/services/test_driver_restart.py",
    "tests/pipeline/test_sdf_training.py",
    "tests/pipeline/test_poses.py",
    "tests/pipeline/test_opacity_training.py",
    "tests/services/test_cancel.py",
    "tests/pipeline/test_data_parallel.py",
)


def pytest_configure(config) -> None:
    """One persistent JAX compilation cache for every process of the run and the next: the
    test processes, their local Rays' workers, the drivers the dispatcher starts and the test
    clusters' nodes all inherit it. Whole jobs at the same settings recur in many modules, and
    on 2 cores compiling is much of their time. Bounded (least recently used entries go
    first), which also makes JAX lock the cache against concurrent writers."""
    if "PYTEST_XDIST_WORKER" in os.environ or "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return  # a worker inherits the controller's; a developer's own cache is kept
    cache = Path(tempfile.gettempdir()) / f"kiln-tests-jax-cache-{os.getuid()}"
    cache.mkdir(exist_ok=True)
    # The product's settings (workers/compile_cache.py): bounded, every compilation kept.
    os.environ.update(compile_cache.variables(str(cache)))


def pytest_collection_modifyitems(config, items) -> None:
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}

    def order(item) -> int:
        path = Path(str(item.fspath)).relative_to(config.rootpath).as_posix()
        return rank.get(path, len(rank))

    items.sort(key=order)  # stable: the rest keep their order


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


# S3 for tests: moto's server on 127.0.0.1, in an environment where boto3 and urllib talk to
# nothing else. A module that builds its own boto3 clients marks itself
# `pytestmark = pytest.mark.usefixtures("aws_env")`.
@pytest.fixture(scope="module")
def aws_env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Dummy credentials, no profiles, no proxies: boto3 and urllib talk only to 127.0.0.1."""
    nowhere = tmp_path_factory.mktemp("aws") / "absent"
    with pytest.MonkeyPatch.context() as env:
        env.setenv("AWS_ACCESS_KEY_ID", "testing")
        env.setenv("AWS_SECRET_ACCESS_KEY", "testing")
        env.setenv("AWS_DEFAULT_REGION", "us-east-1")
        env.setenv("AWS_CONFIG_FILE", str(nowhere))
        env.setenv("AWS_SHARED_CREDENTIALS_FILE", str(nowhere))
        env.setenv("AWS_EC2_METADATA_DISABLED", "true")
        env.setenv("NO_PROXY", "127.0.0.1,localhost")
        for name in (
            "AWS_SESSION_TOKEN",
            "AWS_PROFILE",
            "AWS_ENDPOINT_URL",
            "AWS_ENDPOINT_URL_S3",
            "KILN_S3_ENDPOINT_URL",
            "HTTP_PROXY",
            "HTTPS_PROXY",
            "ALL_PROXY",
            "http_proxy",
            "https_proxy",
            "all_proxy",
        ):
            env.delenv(name, raising=False)
        yield


@pytest.fixture(scope="module")
def moto_endpoint(aws_env) -> Iterator[str]:
    """URL of a moto S3 server on 127.0.0.1 at a port the OS picked (in `aws_env`)."""
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()
