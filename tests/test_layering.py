"""Imports point down only: services -> workers -> pipeline; services never imports JAX."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Modules each layer must never import (top-level package names).
FORBIDDEN = {
    "pipeline": {"workers", "services", "ray", "fastapi", "starlette", "sqlalchemy", "boto3"},
    "workers": {"services", "fastapi", "starlette", "sqlalchemy"},
    "services": {"jax", "jaxlib", "optax"},
}


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layer_imports_point_down(layer):
    files = sorted((ROOT / layer).rglob("*.py"))
    assert files, f"{layer}/ has no modules"
    offences = {
        str(path.relative_to(ROOT)): sorted(imported_packages(path) & FORBIDDEN[layer])
        for path in files
    }
    offences = {path: bad for path, bad in offences.items() if bad}
    assert not offences, f"{layer}/ imports what it must not: {offences}"


def test_services_do_not_load_jax():
    """Importing the CLI (and so `kiln --help`) or the API app loads no JAX (nor Ray): commands
    that run JAX-backed pipeline code locally import it inside the command, and the service
    runs jobs in driver processes of their own."""
    code = (
        "import sys, services.cli.main, services.api.app; "
        "print(sorted(m for m in ('jax', 'optax', 'ray') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
