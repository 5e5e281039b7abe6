"""deploy/Dockerfile: the targets compose and the chart use exist, the API image runs a command
the real CLI accepts, the worker images hold the whole kiln package (stages import pipeline/
and workers/), and the build context carries what `pip install .` needs. No Docker engine
here: the images themselves are built by `docker compose build` (deploy/README.md)."""

from __future__ import annotations

import json
import tomllib

import pytest

from services.cli.main import build_parser
from tests.deploy.deploy_files import (
    API_COMMAND,
    DOCKERFILE,
    REPO,
    compose,
    dockerfile_stages,
    stage_args,
)

PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


@pytest.fixture(scope="module")
def stages():
    return dockerfile_stages()[1]


def package_dirs() -> set[str]:
    """The top-level packages pyproject.toml installs (`pipeline*` -> `pipeline`)."""
    include = PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"]
    return {pattern.rstrip("*") for pattern in include}


def instructions(stage, keyword: str) -> list[str]:
    return [rest for kw, rest in stage.instructions if kw == keyword]


def test_compose_builds_existing_targets(stages):
    for name, service in compose()["services"].items():
        if "build" in service:
            assert service["build"]["dockerfile"] == "deploy/Dockerfile", name
            assert service["build"]["target"] in stages, name
    assert {"api", "worker", "worker-cuda"} <= set(stages)


def test_the_api_image_runs_kiln_serve_on_all_interfaces(stages):
    (cmd,) = instructions(stages["api"], "CMD")
    assert json.loads(cmd) == API_COMMAND
    args = build_parser().parse_args(API_COMMAND[1:])
    assert (args.command, args.host, args.port) == ("serve", "0.0.0.0", 8000)
    assert instructions(stages["api"], "EXPOSE") == ["8000"]
    (check,) = instructions(stages["api"], "HEALTHCHECK")
    assert "http://127.0.0.1:8000/healthz" in check


def test_every_image_holds_the_kiln_environment(stages):
    """Each runtime target copies the environment built with the package installed."""
    sources = {"api": "build", "worker": "build", "worker-cuda": "build-cuda"}
    for target, source in sources.items():
        assert f"--from={source} /opt/kiln /opt/kiln" in instructions(stages[target], "COPY")
        assert stages[target].base == "runtime", target
    build = stages["build"]
    copied = {rest.split()[0] for rest in instructions(build, "COPY")}
    packages = package_dirs()
    assert packages <= copied and "pyproject.toml" in copied
    installs = " ".join(instructions(build, "RUN"))
    assert "pip install -c /opt/kiln/constraints.txt --no-deps ." in installs
    assert "import pipeline, workers, services.api.app, ray" in installs  # checked at build
    assert "ray[default,client]==${RAY_VERSION}" in installs  # metrics agent, Ray Client


def test_the_cuda_image_adds_the_gpu_extra(stages):
    assert "gpu" in PYPROJECT["project"]["optional-dependencies"]
    assert any('".[gpu]"' in run for run in instructions(stages["build-cuda"], "RUN"))
    assert stages["build-cuda"].base == "build"


def test_ray_nodes_start_ray_and_kuberay_can_find_it(stages):
    for target in ("worker", "worker-cuda"):
        (cmd,) = instructions(stages[target], "CMD")
        assert "ray start --block" in cmd and "--metrics-export-port=8080" in cmd
    runtime = " ".join(instructions(stages["runtime"], "RUN"))
    # KubeRay runs `bash -lc "ray start ..."` (a login shell resets PATH) and probes with wget.
    assert "/etc/profile.d/" in runtime and "/opt/kiln/bin" in runtime
    assert "wget" in runtime


def test_ray_version_is_pinned_once(stages):
    assert stage_args(stages)["RAY_VERSION"].count(".") == 2
    text = DOCKERFILE.read_text()
    assert text.count("ARG RAY_VERSION") == 1


def test_the_build_context_carries_the_package():
    ignore = (REPO / "deploy" / "Dockerfile.dockerignore").read_text().split("\n")
    patterns = [line.strip() for line in ignore if line.strip() and not line.startswith("#")]
    assert patterns[0] == "*"  # everything out, then what the build copies back in
    included = {p[1:] for p in patterns if p.startswith("!")}
    packages = package_dirs()
    assert packages | {"pyproject.toml", PYPROJECT["project"]["readme"]} <= included
    for name in included:
        assert (REPO / name).exists(), name
