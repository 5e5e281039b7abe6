"""docker-compose.yml and .env.example: every service is buildable or pulled and health-checked,
the dependencies and volumes hold together, and the KILN_* settings are real, complete for
production and point at the services the stack runs."""

from __future__ import annotations

import re
import urllib.parse

import pytest
from pydantic import ValidationError

from tests.deploy import deploy_files as files
from tests.deploy.deploy_files import (
    KILN_VARIABLES_OUTSIDE_SETTINGS,
    command_words,
    compose,
    known_kiln_variables,
    read_env_file,
    service_environment,
    settings_from,
)

RAY_NODES = ("ray-head", "ray-worker", "ray-worker-gpu")
S3_VARIABLES = ("KILN_S3_ENDPOINT_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY")


@pytest.fixture(scope="module")
def stack() -> dict:
    return compose()


@pytest.fixture(scope="module")
def services(stack) -> dict:
    return stack["services"]


def one_shots(services: dict) -> set[str]:
    """Services another one waits on to *finish* (condition service_completed_successfully)."""
    return {
        name
        for service in services.values()
        for name, dependency in (service.get("depends_on") or {}).items()
        if dependency.get("condition") == "service_completed_successfully"
    }


def test_the_stack_has_the_services_the_issue_names(services):
    wanted = {"api", "ray-head", "ray-worker", "ray-worker-gpu", "minio", "minio-init"}
    wanted |= {"postgres", "prometheus", "grafana"}
    assert wanted <= set(services)


def test_every_service_has_an_image_or_a_build(services):
    for name, service in services.items():
        assert service.get("image") or service.get("build"), name
        if "build" in service:
            build = service["build"]
            assert (files.REPO / build["context"] / build["dockerfile"]).is_file(), name


def test_every_long_running_service_has_a_health_check(services):
    """One-shot services (waited on to complete, restart "no") have nothing to be healthy
    about; every other service has a real test command."""
    shots = one_shots(services)
    assert shots == {"minio-init"}
    for name, service in services.items():
        if name in shots:
            assert service.get("restart") == "no", name
            continue
        check = service.get("healthcheck")
        assert check and not check.get("disable"), f"{name} has no health check"
        test = check["test"]
        assert test[0] in ("CMD", "CMD-SHELL") and len(test) > 1 and all(test[1:]), name


def test_dependencies_exist_and_wait_for_health_where_there_is_a_check(services):
    for name, service in services.items():
        for target, dependency in (service.get("depends_on") or {}).items():
            assert target in services, f"{name} depends on unknown {target}"
            if dependency["condition"] == "service_healthy":
                assert "healthcheck" in services[target], f"{name} waits on {target}'s health"
    api = services["api"]["depends_on"]
    assert api["postgres"]["condition"] == "service_healthy"
    assert api["minio-init"]["condition"] == "service_completed_successfully"
    assert api["ray-head"]["condition"] == "service_healthy"


def test_named_volumes_are_declared(stack, services):
    declared = set(stack.get("volumes") or {})
    used = set()
    for service in services.values():
        for volume in service.get("volumes") or []:
            source = volume.split(":")[0]
            if not source.startswith((".", "/")):
                used.add(source)
            else:
                assert (files.REPO / source).exists(), f"bind mount {source} is missing"
    assert used == declared
    assert {"postgres-data", "minio-data"} <= used


def test_ray_workers_scale_and_gpu_workers_reserve_gpus(services):
    for name in ("ray-worker", "ray-worker-gpu"):
        worker = services[name]
        # `--scale` needs no fixed container name and no host port.
        assert "container_name" not in worker and "ports" not in worker, name
        words = command_words(worker)
        assert words[:2] == ["ray", "start"] and "--block" in words
        assert "--address=ray-head:6379" in words
    gpu = services["ray-worker-gpu"]
    devices = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert any("gpu" in device["capabilities"] for device in devices)
    assert gpu["build"]["target"] == "worker-cuda" and gpu["profiles"] == ["gpu"]
    assert services["ray-worker"]["build"]["target"] == "worker"


def test_every_kiln_variable_set_anywhere_is_one_the_code_reads(services):
    known = known_kiln_variables()
    found = {}
    for name, service in services.items():
        for variable in service_environment(service):
            found.setdefault(variable, f"docker-compose.yml {name}")
    for variable in read_env_file():
        found.setdefault(variable, ".env.example")
    kiln = {variable: where for variable, where in found.items() if variable.startswith("KILN_")}
    assert len(kiln) >= 6
    unknown = {variable: where for variable, where in kiln.items() if variable not in known}
    assert not unknown, f"KILN_ variables nothing reads: {unknown}"


def test_every_variable_read_outside_settings_is_where_it_is_said_to_be():
    for variable, module in KILN_VARIABLES_OUTSIDE_SETTINGS.items():
        source = files.module_source(module)
        assert f'"{variable}"' in source, f"{module} no longer reads {variable}"
    assert "KILN_DATABASE_URL" in known_kiln_variables()  # from Settings' fields


def test_the_api_settings_pass_production_validation(services, monkeypatch):
    settings = settings_from(service_environment(services["api"]), monkeypatch)
    assert settings.environment == "production"
    assert settings.database_url.startswith("postgresql+psycopg://")
    assert settings.store_url.startswith("s3://")
    # Cluster mode: the drivers run on the cluster, submitted through its Jobs API.
    assert settings.ray_jobs_address == "http://ray-head:8265"
    assert settings.viewer_secret


def test_production_without_a_database_is_refused(services, monkeypatch):
    """The check above can fail: the same environment less the database URL is refused."""
    environment = service_environment(services["api"])
    environment.pop("KILN_DATABASE_URL")
    with pytest.raises(ValidationError, match="KILN_DATABASE_URL"):
        settings_from(environment, monkeypatch)


def test_production_without_a_viewer_secret_is_refused(services, monkeypatch):
    """Replicas that each made their own secret would not open each other's viewer links."""
    environment = service_environment(services["api"])
    environment.pop("KILN_VIEWER_SECRET")
    with pytest.raises(ValidationError, match="KILN_VIEWER_SECRET"):
        settings_from(environment, monkeypatch)


def test_the_api_points_at_the_services_of_the_stack(services):
    api = service_environment(services["api"])
    database = urllib.parse.urlsplit(api["KILN_DATABASE_URL"])
    postgres = service_environment(services["postgres"])
    assert (database.hostname, database.port) == ("postgres", 5432)
    assert database.username == postgres["POSTGRES_USER"]
    assert database.password == postgres["POSTGRES_PASSWORD"]
    assert database.path == "/" + postgres["POSTGRES_DB"]

    minio = service_environment(services["minio"])
    assert urllib.parse.urlsplit(api["KILN_S3_ENDPOINT_URL"]).hostname == "minio"
    assert api["AWS_ACCESS_KEY_ID"] == minio["MINIO_ROOT_USER"]
    assert api["AWS_SECRET_ACCESS_KEY"] == minio["MINIO_ROOT_PASSWORD"]
    bucket = urllib.parse.urlsplit(api["KILN_STORE_URL"]).netloc
    init = service_environment(services["minio-init"])
    assert init["S3_BUCKET"] == bucket
    script = " ".join(services["minio-init"]["entrypoint"])
    assert 'mb --ignore-existing "kiln/$S3_BUCKET"' in script

    jobs = urllib.parse.urlsplit(api["KILN_RAY_JOBS_ADDRESS"])
    head = command_words(services["ray-head"])
    assert jobs.hostname == "ray-head" and f"--dashboard-port={jobs.port}" in head
    assert "--dashboard-host=0.0.0.0" in head  # the Jobs API answers other containers
    # One token for the API's Jobs API client and every Ray node.
    tokens = {service_environment(services[n])["RAY_AUTH_TOKEN"] for n in ("api", *RAY_NODES)}
    assert len(tokens) == 1 and tokens != {""}
    assert services["api"]["command"] == files.API_COMMAND


def test_every_ray_node_reaches_the_store_as_the_api_does(services):
    """Stage tasks read and write the store on the Ray nodes, with the API's S3 settings."""
    api = service_environment(services["api"])
    for name in RAY_NODES:
        node = service_environment(services[name])
        assert {v: node.get(v) for v in S3_VARIABLES} == {v: api[v] for v in S3_VARIABLES}, name


def test_env_example_defines_every_variable_compose_requires():
    text = files.COMPOSE_FILE.read_text()
    required = set(re.findall(r"\$\{([A-Za-z_][A-Za-z0-9_]*):?\?", text))
    assert {"POSTGRES_PASSWORD", "MINIO_ROOT_PASSWORD", "KILN_VIEWER_SECRET"} <= required
    assert required <= set(read_env_file())
    with pytest.raises(files.MissingVariable, match="POSTGRES_PASSWORD"):
        compose({k: v for k, v in read_env_file().items() if k != "POSTGRES_PASSWORD"})


def test_interpolation_follows_compose_rules():
    env = {"SET": "x", "EMPTY": ""}
    assert files.interpolate("${SET:-d} ${EMPTY:-d} ${EMPTY-d} ${UNSET-d} $$SET $SET", env) == (
        "x d  d $SET x"
    )
    with pytest.raises(files.MissingVariable):
        files.interpolate("${EMPTY:?needed}", env)


@pytest.mark.parametrize("profiles", [(), ("--profile", "gpu")], ids=["default", "gpu"])
def test_docker_compose_accepts_the_file_and_agrees_with_this_reading(services, profiles):
    """Docker Compose's own loader (schema, merge keys, interpolation) accepts the stack, and
    what it makes of each service's environment and command is what these tests read."""
    model = files.docker_compose_config(*profiles)
    expected = set(services) - (set() if profiles else {"ray-worker-gpu"})
    assert set(model["services"]) == expected
    for name in expected:
        ours, theirs = services[name], model["services"][name]
        environment = theirs.get("environment", {})
        environment = {k: (v or "").replace("$$", "$") for k, v in environment.items()}
        assert environment == service_environment(ours), name
        if "command" in ours:
            assert [w.replace("$$", "$") for w in theirs["command"]] == ours["command"], name
    if profiles:
        devices = model["services"]["ray-worker-gpu"]["deploy"]["resources"]["reservations"]
        assert devices["devices"][0]["capabilities"] == ["gpu"]


def test_docker_compose_refuses_a_stack_without_its_secrets(tmp_path):
    env = tmp_path / "env"
    kept = {k: v for k, v in read_env_file().items() if k != "POSTGRES_PASSWORD"}
    env.write_text("".join(f"{k}={v}\n" for k, v in kept.items()))
    with pytest.raises(files.ComposeError, match="POSTGRES_PASSWORD"):
        files.docker_compose_config(env_file=env)
