"""yamllint (with the repository's .yamllint) on every YAML file in the repository, and on the
Helm chart's rendered manifests: the templates are Go templates, their output is the YAML."""

from __future__ import annotations

import subprocess

import pytest

from tests.conftest import unavailable
from tests.deploy.deploy_files import (
    EXTERNAL_VALUES,
    FULL_VALUES,
    REPO,
    manifests_text,
    render_chart,
)


@pytest.fixture(scope="module")
def yamllint():
    try:
        from yamllint import config, linter
    except ImportError:
        unavailable("yamllint is not installed (pip install -e '.[dev]')")
    return config.YamlLintConfig(file=str(REPO / ".yamllint")), linter


def repository_yaml_files() -> list[str]:
    """Tracked and untracked-but-not-ignored YAML files (what a commit would hold)."""
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "--", "*.yml", "*.yaml"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    if listed.returncode != 0:
        unavailable(f"git ls-files failed: {listed.stderr.strip()}")
    names = {name for name in listed.stdout.splitlines() if (REPO / name).is_file()}
    return sorted(names | {".yamllint"})


def problems(yamllint, text: str, path: str) -> list[str]:
    conf, linter = yamllint
    return [f"{path}:{p.line}:{p.column} {p.level} {p.message}" for p in linter.run(text, conf)]


def test_every_yaml_file_is_clean(yamllint):
    conf, _ = yamllint
    paths = [p for p in repository_yaml_files() if not conf.is_file_ignored(p)]
    expected = {
        "docker-compose.yml",
        "deploy/prometheus/prometheus.yml",
        "deploy/grafana/provisioning/datasources/prometheus.yml",
        "deploy/grafana/provisioning/dashboards/kiln.yml",
        "helm/kiln/Chart.yaml",
        "helm/kiln/values.yaml",
    }
    assert expected <= set(paths)
    assert not any(p.startswith("helm/kiln/templates/") for p in paths)
    found = [line for p in paths for line in problems(yamllint, (REPO / p).read_text(), p)]
    assert not found, "\n".join(found)


@pytest.mark.parametrize(
    "values", [{}, FULL_VALUES, EXTERNAL_VALUES], ids=["defaults", "full", "external"]
)
def test_rendered_manifests_are_clean(yamllint, values):
    text = manifests_text(render_chart(values))
    assert text.count("\n---\n") >= 5
    found = problems(yamllint, text, f"rendered {values and 'values' or 'defaults'}")
    assert not found, "\n".join(found)


def test_the_linter_catches_problems(yamllint):
    assert problems(yamllint, "a: 1\na: 2\nb:   [1,2]  \n", "bad.yaml")
