"""The deployment files as data, for the tests in this package: the compose file with its
`${...}` interpolated the way `docker compose` does, `.env.example`, deploy/Dockerfile's
stages, the Helm chart rendered offline (helm-python-sdk), and the one list of the `KILN_*`
variables the code reads."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shlex
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from services.settings import Settings
from tests.conftest import unavailable

REPO = Path(__file__).resolve().parents[2]
COMPOSE_FILE = REPO / "docker-compose.yml"
ENV_EXAMPLE = REPO / ".env.example"
DOCKERFILE = REPO / "deploy" / "Dockerfile"
CHART = REPO / "helm" / "kiln"

API_COMMAND = ["kiln", "serve", "--host", "0.0.0.0", "--port", "8000"]

# `KILN_*` variables read outside `Settings`, with the module that reads each. The code has no
# single list of them; each entry is checked against its module's source
# (test_compose.py::test_every_variable_read_outside_settings_is_where_it_is_said_to_be).
KILN_VARIABLES_OUTSIDE_SETTINGS = {
    "KILN_SERVER": "services.cli.client",  # the CLI's server URL
    "KILN_API_KEY": "services.cli.client",  # the CLI's key
    "KILN_S3_ENDPOINT_URL": "workers.artifact_store",  # open_store's S3 endpoint
    "KILN_LPIPS_WEIGHTS": "pipeline.lpips",  # the LPIPS weights file
    "KILN_CHROMIUM": "workers.headless_chromium",  # the viewer bench's browser
}


def settings_variables() -> set[str]:
    """The environment variable of every field of `services.settings.Settings`."""
    prefix = Settings.model_config["env_prefix"]
    return {f"{prefix}{name}".upper() for name in Settings.model_fields}


def known_kiln_variables() -> set[str]:
    return settings_variables() | set(KILN_VARIABLES_OUTSIDE_SETTINGS)


def settings_from(environment: dict[str, str], monkeypatch) -> Settings:
    """`Settings()` as a process whose only KILN_* variables are `environment`'s reads them."""
    for variable in [v for v in os.environ if v.startswith("KILN_")]:
        monkeypatch.delenv(variable)
    for variable, value in environment.items():
        monkeypatch.setenv(variable, value)
    return Settings()


def module_source(module: str) -> str:
    """A module's source text, found without importing it (pipeline.lpips would load JAX)."""
    spec = importlib.util.find_spec(module)
    assert spec is not None and spec.origin, f"module {module} not found"
    return Path(spec.origin).read_text()


# --- .env and compose interpolation ---------------------------------------------------------


def read_env_file(path: Path = ENV_EXAMPLE) -> dict[str, str]:
    """KEY=VALUE lines (comments and blank lines skipped), as `docker compose` reads .env."""
    values = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        key, sep, value = line.partition("=")
        assert sep and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key), f"{path}:{number}: {line!r}"
        values[key] = value
    return values


_VARIABLE = re.compile(
    r"\$\$|\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}"
    r"|\$(?P<bare>[A-Za-z_][A-Za-z0-9_]*)"
)


class MissingVariable(KeyError):
    pass


def interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's interpolation: `$$`, `${VAR}`, `$VAR`, `${VAR:-default}`, `${VAR-default}`,
    `${VAR:?message}` and `${VAR?message}` (the last two fail when VAR is unset)."""

    def replace(match: re.Match) -> str:
        if match.group(0) == "$$":
            return "$"
        name = match.group("name") or match.group("bare")
        op, arg = match.group("op"), match.group("arg") or ""
        value = env.get(name)
        empty = value is None or (value == "" and op and op.startswith(":"))
        if op in (":-", "-") and empty:
            return arg
        if op in (":?", "?") and empty:
            raise MissingVariable(f"{name}: {arg}")
        return value if value is not None else ""

    return _VARIABLE.sub(replace, text)


def interpolate_tree(node: Any, env: dict[str, str]) -> Any:
    if isinstance(node, str):
        return interpolate(node, env)
    if isinstance(node, list):
        return [interpolate_tree(item, env) for item in node]
    if isinstance(node, dict):
        return {key: interpolate_tree(value, env) for key, value in node.items()}
    return node


def raw_compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE_FILE.read_text())


def compose(env: dict[str, str] | None = None) -> dict[str, Any]:
    """The compose file as `docker compose` sees it with `env` as .env (.env.example's)."""
    return interpolate_tree(raw_compose(), read_env_file() if env is None else env)


def service_environment(service: dict[str, Any]) -> dict[str, str]:
    """A service's `environment`, a mapping or a list of KEY=VALUE, as a dict."""
    environment = service.get("environment") or {}
    if isinstance(environment, list):
        return dict(item.partition("=")[::2] for item in environment)
    return {key: "" if value is None else str(value) for key, value in environment.items()}


def command_words(service: dict[str, Any]) -> list[str]:
    """A service's command as words; a `bash -c "exec ..."` is split into the script's words."""
    command = service.get("command") or []
    words = shlex.split(command) if isinstance(command, str) else list(command)
    if words[:2] == ["bash", "-c"]:
        words = shlex.split(words[2])
    return words[1:] if words[:1] == ["exec"] else words


# --- deploy/Dockerfile --------------------------------------------------------------------------


@dataclass
class Stage:
    name: str
    base: str
    instructions: list[tuple[str, str]] = field(default_factory=list)


def dockerfile_stages(path: Path = DOCKERFILE) -> tuple[dict[str, str], dict[str, Stage]]:
    """(global ARGs with their defaults, stages by name), parsed by BuildKit's own parser
    (the `dockerfile` package). Each instruction is (keyword, its text after the keyword);
    an exec-form CMD's text is its JSON array."""
    try:
        import dockerfile
    except ImportError:
        unavailable("the dockerfile package is not installed (pip install -e '.[dev]')")
    global_args: dict[str, str] = {}
    stages: dict[str, Stage] = {}
    stage = None
    for command in dockerfile.parse_file(str(path)):
        keyword = command.cmd.upper()
        if keyword == "FROM":
            words = command.value
            assert len(words) == 3 and words[1].upper() == "AS", f"unnamed stage: {words}"
            stage = stages[words[2]] = Stage(words[2], words[0])
            continue
        if command.json:
            text = json.dumps(list(command.value))
        else:
            text = command.original.split(None, 1)[1]
            text = " ".join(text.split())  # continuation lines joined, as the shell sees them
        if stage is None:
            assert keyword == "ARG", f"{keyword} before the first FROM"
            name, _, default = text.partition("=")
            global_args[name] = default
        else:
            stage.instructions.append((keyword, text))
    return global_args, stages


def stage_args(stages: dict[str, Stage]) -> dict[str, str]:
    """Every ARG with a default declared inside a stage, by name."""
    return {
        name: default
        for stage in stages.values()
        for keyword, rest in stage.instructions
        if keyword == "ARG"
        for name, _, default in [rest.partition("=")]
    }


# --- docker compose's own loader ------------------------------------------------------------------


def docker_compose_config(*args: str, env_file: Path = ENV_EXAMPLE) -> dict[str, Any]:
    """`docker compose config` by Docker Compose itself (the compose-go package ships the
    binary; no engine needed), with `env_file` as .env: the normalised model."""
    try:
        import compose
    except ImportError:
        unavailable("compose-go is not installed (pip install -e '.[dev]')")
    binary = Path(compose.__file__).parent / "docker-compose"
    command = [str(binary), "--project-directory", str(REPO), "-f", str(COMPOSE_FILE)]
    command += ["--env-file", str(env_file), *args, "config", "--format", "json"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60, env=_bare_env())
    if done.returncode != 0:
        raise ComposeError(done.stderr.strip())
    return json.loads(done.stdout)


class ComposeError(Exception):
    pass


def _bare_env() -> dict[str, str]:
    """The environment without variables the compose file reads, so .env.example decides."""
    names = set(read_env_file()) | set(re.findall(r"\$\{(\w+)", COMPOSE_FILE.read_text()))
    return {k: v for k, v in os.environ.items() if k not in names and not k.startswith("COMPOSE")}


# --- the Helm chart -----------------------------------------------------------------------------

RELEASE, NAMESPACE = "kiln", "kiln"

FULL_VALUES = {
    "ray": {"gpuWorkers": {"enabled": True, "replicas": 1, "minReplicas": 0, "maxReplicas": 3}},
    "postgresql": {"enabled": True},
    "minio": {"enabled": True},
    "ingress": {
        "enabled": True,
        "className": "nginx",
        "hosts": [{"host": "kiln.example.org", "paths": [{"path": "/", "pathType": "Prefix"}]}],
        "tls": [{"secretName": "kiln-tls", "hosts": ["kiln.example.org"]}],
    },
    "metrics": {"serviceMonitor": {"enabled": True, "labels": {"release": "monitoring"}}},
}

EXTERNAL_VALUES = {
    "postgresql": {"enabled": False},
    "minio": {"enabled": False},
    "database": {"existingSecret": "kiln-database", "existingSecretKey": "url"},
    "s3": {"bucket": "scenes", "prefix": "kiln/", "region": "eu-west-1"},
    "serviceAccount": {"annotations": {"eks.amazonaws.com/role-arn": "arn:aws:iam::1:role/k"}},
}


def helm():
    try:
        import helm_python
    except ImportError:
        unavailable("helm-python-sdk is not installed (pip install -e '.[dev]')")
    return helm_python


def render_chart(values: dict[str, Any] | None = None) -> dict[str, str]:
    """Template path -> rendered text, as `helm template` would print it."""
    chart = helm().Chart.load(str(CHART))
    return chart.render(values or {}, name=RELEASE, namespace=NAMESPACE, is_install=True)


def manifests_text(rendered: dict[str, str]) -> str:
    """The rendered YAML templates as one multi-document stream (NOTES.txt left out)."""
    parts = [text.strip() for path, text in sorted(rendered.items()) if path.endswith(".yaml")]
    return "".join(f"---\n{part}\n" for part in parts if part)


def manifests(values: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    text = manifests_text(render_chart(values))
    return [doc for doc in yaml.safe_load_all(text) if doc]


def by_kind(docs: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    return [doc for doc in docs if doc["kind"] == kind]


def one(docs: list[dict[str, Any]], kind: str, name: str | None = None) -> dict[str, Any]:
    found = [d for d in by_kind(docs, kind) if name is None or d["metadata"]["name"] == name]
    assert len(found) == 1, f"expected one {kind} {name or ''}, found {len(found)}"
    return found[0]


def container_environment(
    container: dict[str, Any], docs: list[dict[str, Any]], external: dict[str, dict[str, str]]
) -> dict[str, str]:
    """A container's environment as Kubernetes would build it: envFrom ConfigMaps, then env
    (values, ConfigMap and Secret keys). Secrets not rendered by the chart come from
    `external` (name -> data)."""
    configmaps = {d["metadata"]["name"]: d.get("data", {}) for d in by_kind(docs, "ConfigMap")}
    secrets = {d["metadata"]["name"]: d.get("stringData", {}) for d in by_kind(docs, "Secret")}
    secrets.update(external)
    environment: dict[str, str] = {}
    for source in container.get("envFrom", []):
        environment.update(configmaps[source["configMapRef"]["name"]])
    for variable in container.get("env", []):
        if "value" in variable:
            environment[variable["name"]] = variable["value"]
            continue
        ref = variable["valueFrom"]
        if "secretKeyRef" in ref:
            source, key = secrets[ref["secretKeyRef"]["name"]], ref["secretKeyRef"]["key"]
        else:
            source, key = configmaps[ref["configMapKeyRef"]["name"]], ref["configMapKeyRef"]["key"]
        assert key in source, f"{variable['name']}: no key {key!r} in its source"
        environment[variable["name"]] = source[key]
    return environment


def pod_templates(docs: list[dict[str, Any]]) -> list[tuple[str, dict[str, Any]]]:
    """(owner, pod template) of every workload, RayCluster groups included."""
    found = []
    for doc in docs:
        name = f"{doc['kind']}/{doc['metadata']['name']}"
        if doc["kind"] in ("Deployment", "StatefulSet", "Job"):
            found.append((name, doc["spec"]["template"]))
        elif doc["kind"] == "RayCluster":
            found.append((f"{name}/head", doc["spec"]["headGroupSpec"]["template"]))
            for group in doc["spec"].get("workerGroupSpecs", []):
                found.append((f"{name}/{group['groupName']}", group["template"]))
    return found
