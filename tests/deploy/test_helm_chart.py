"""The Helm chart, rendered offline with helm-python-sdk (Helm's Go SDK): `helm lint` is clean,
every manifest is valid against the Kubernetes schemas (kubernetes-validate, strict), the
KubeRay RayCluster and the Prometheus-operator monitors use only fields their CRDs define, and
the settings the pods get are complete and consistent."""

from __future__ import annotations

import copy
import re
import urllib.parse

import pytest
import yaml

from tests.conftest import unavailable
from tests.deploy.deploy_files import (
    API_COMMAND,
    CHART,
    EXTERNAL_VALUES,
    FULL_VALUES,
    NAMESPACE,
    by_kind,
    container_environment,
    dockerfile_stages,
    helm,
    known_kiln_variables,
    manifests,
    one,
    pod_templates,
    render_chart,
    settings_from,
    stage_args,
)

VALUES = {"defaults": {}, "full": FULL_VALUES, "external": EXTERNAL_VALUES}
EXTERNAL_SECRETS = {"kiln-database": {"url": "postgresql+psycopg://kiln:pw@db.internal:5432/kiln"}}
# Kinds whose schemas kubernetes-validate does not ship (custom resources), checked below.
CUSTOM_KINDS = {"RayCluster", "ServiceMonitor", "PodMonitor"}

# --- KubeRay's RayCluster, ray.io/v1 ----------------------------------------------------------
# The fields of the KubeRay v1.4 API reference (ray-project/kuberay docs/reference/api.md,
# "ray.io/v1": RayClusterSpec, HeadGroupSpec, WorkerGroupSpec, AutoscalerOptions). Pod
# templates inside are Kubernetes PodTemplateSpecs and are checked with Kubernetes' schema.
RAY_CLUSTER_SPEC = {
    "allowed": {
        "suspend", "managedBy", "autoscalerOptions", "headServiceAnnotations",
        "enableInTreeAutoscaling", "gcsFaultToleranceOptions", "headGroupSpec", "rayVersion",
        "workerGroupSpecs",
    },
    "required": {"headGroupSpec"},
}  # fmt: skip
HEAD_GROUP_SPEC = {
    "allowed": {"template", "headService", "enableIngress", "rayStartParams", "serviceType"},
    "required": {"template"},
}
WORKER_GROUP_SPEC = {
    "allowed": {
        "suspend", "groupName", "replicas", "minReplicas", "maxReplicas", "idleTimeoutSeconds",
        "rayStartParams", "template", "scaleStrategy", "numOfHosts",
    },
    "required": {"groupName", "template", "minReplicas", "maxReplicas"},
}  # fmt: skip
AUTOSCALER_OPTIONS = {
    "allowed": {
        "resources", "image", "imagePullPolicy", "securityContext", "idleTimeoutSeconds",
        "upscalingMode", "version", "env", "envFrom", "volumeMounts",
    },
    "required": set(),
}  # fmt: skip
UPSCALING_MODES = {"Default", "Aggressive", "Conservative"}
SERVICE_TYPES = {"ClusterIP", "NodePort", "LoadBalancer"}

# --- the Prometheus operator's monitors, monitoring.coreos.com/v1 -----------------------------
# From the prometheus-operator API reference (ServiceMonitorSpec, Endpoint, PodMonitorSpec,
# PodMetricsEndpoint); only the fields a chart typically sets are allowed here.
MONITOR_SPEC = {
    "ServiceMonitor": ({"selector", "namespaceSelector", "endpoints", "jobLabel"}, "endpoints"),
    "PodMonitor": ({"selector", "namespaceSelector", "podMetricsEndpoints", "jobLabel"},
                   "podMetricsEndpoints"),
}  # fmt: skip
MONITOR_ENDPOINT = {"port", "path", "interval", "scrapeTimeout", "scheme", "honorLabels"}


def kubernetes_validate():
    try:
        import kubernetes_validate
    except ImportError:
        unavailable("kubernetes-validate is not installed (pip install -e '.[dev]')")
    return kubernetes_validate


def kubernetes_versions() -> list[str]:
    """The oldest Kubernetes the chart claims (Chart.yaml kubeVersion) and the newest that
    kubernetes-validate has schemas for."""
    chart = yaml.safe_load((CHART / "Chart.yaml").read_text())
    oldest = re.fullmatch(r">=\s*(\d+\.\d+)\.\d+(-0)?", chart["kubeVersion"]).group(1)
    return [oldest, kubernetes_validate().latest_version()]


@pytest.fixture(scope="module", params=list(VALUES))
def rendered(request) -> tuple[str, list[dict]]:
    return request.param, manifests(VALUES[request.param])


def check_keys(obj: dict, rule: dict, where: str) -> None:
    assert isinstance(obj, dict), where
    unknown = set(obj) - rule["allowed"]
    assert not unknown, f"{where}: fields the CRD does not define: {sorted(unknown)}"
    missing = rule["required"] - set(obj)
    assert not missing, f"{where}: required fields missing: {sorted(missing)}"


def check_ray_start_params(params: dict, where: str) -> None:
    # object (keys: string, values: string) in the CRD: a number here is refused.
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in params.items()), where


def check_ray_cluster(cluster: dict) -> None:
    assert cluster["apiVersion"] == "ray.io/v1"
    spec = cluster["spec"]
    check_keys(spec, RAY_CLUSTER_SPEC, "spec")
    assert isinstance(spec["rayVersion"], str)
    assert isinstance(spec.get("enableInTreeAutoscaling", False), bool)
    if "autoscalerOptions" in spec:
        options = spec["autoscalerOptions"]
        check_keys(options, AUTOSCALER_OPTIONS, "spec.autoscalerOptions")
        assert options.get("upscalingMode", "Default") in UPSCALING_MODES
        assert isinstance(options.get("idleTimeoutSeconds", 0), int)
    head = spec["headGroupSpec"]
    check_keys(head, HEAD_GROUP_SPEC, "spec.headGroupSpec")
    assert head.get("serviceType", "ClusterIP") in SERVICE_TYPES
    check_ray_start_params(head.get("rayStartParams", {}), "headGroupSpec.rayStartParams")
    names = []
    for group in spec.get("workerGroupSpecs", []):
        where = f"workerGroupSpecs[{group.get('groupName')}]"
        check_keys(group, WORKER_GROUP_SPEC, where)
        check_ray_start_params(group.get("rayStartParams", {}), where)
        counts = [group["minReplicas"], group.get("replicas", group["minReplicas"])]
        counts.append(group["maxReplicas"])
        assert all(isinstance(n, int) and n >= 0 for n in counts), where
        assert counts == sorted(counts), f"{where}: needs min <= replicas <= max, got {counts}"
        names.append(group["groupName"])
    assert len(names) == len(set(names)), "worker group names must be unique"


def check_monitor(monitor: dict) -> None:
    allowed, endpoints_key = MONITOR_SPEC[monitor["kind"]]
    assert monitor["apiVersion"] == "monitoring.coreos.com/v1"
    spec = monitor["spec"]
    assert set(spec) <= allowed and {"selector", endpoints_key} <= set(spec), monitor["kind"]
    assert spec["selector"]["matchLabels"]
    for endpoint in spec[endpoints_key]:
        assert set(endpoint) <= MONITOR_ENDPOINT and "port" in endpoint, endpoint


def test_helm_lint_is_clean():
    for values in VALUES.values():
        report = helm().lint(str(CHART), values, strict=True)
        assert not report["errors"], report
        serious = [m for m in report["messages"] if m["severity"] >= 2]
        assert not serious, serious


def test_every_manifest_is_valid_for_kubernetes(rendered):
    validator = kubernetes_validate()
    name, docs = rendered
    assert {"Deployment", "Service", "ConfigMap", "Secret", "RayCluster"} <= {
        d["kind"] for d in docs
    }
    for version in kubernetes_versions():
        for doc in docs:
            if doc["kind"] in CUSTOM_KINDS:
                continue
            validator.validate(doc, version, strict=True)
        # The pod templates inside the RayCluster, as Kubernetes PodTemplates.
        for owner, template in pod_templates(by_kind(docs, "RayCluster")):
            wrapped = {
                "apiVersion": "v1",
                "kind": "PodTemplate",
                "metadata": {"name": owner.replace("/", "-").lower()},
                "template": template,
            }
            validator.validate(wrapped, version, strict=True)


def test_the_validator_refuses_unknown_fields():
    validator = kubernetes_validate()
    deployment = copy.deepcopy(one(manifests(), "Deployment"))
    deployment["spec"]["template"]["spec"]["containers"][0]["imagePullPolcy"] = "Always"
    with pytest.raises(validator.ValidationError):
        validator.validate(deployment, kubernetes_versions()[0], strict=True)


def test_the_ray_cluster_matches_kuberays_crd(rendered):
    name, docs = rendered
    check_ray_cluster(one(docs, "RayCluster"))


def test_the_ray_cluster_check_refuses_what_kuberay_would():
    cluster = one(manifests(FULL_VALUES), "RayCluster")
    for mutate in (
        lambda c: c["spec"].update(workerGroups=[]),  # a misspelt field
        lambda c: c["spec"]["workerGroupSpecs"][0].update(minReplicas=5),
        lambda c: c["spec"]["headGroupSpec"]["rayStartParams"].update({"num-cpus": 0}),
        lambda c: c["spec"]["workerGroupSpecs"][1].update(groupName="cpu"),
    ):
        broken = copy.deepcopy(cluster)
        mutate(broken)
        with pytest.raises(AssertionError):
            check_ray_cluster(broken)


def test_the_ray_cluster_autoscales_cpu_and_gpu_groups():
    cluster = one(manifests(FULL_VALUES), "RayCluster")
    spec = cluster["spec"]
    assert spec["enableInTreeAutoscaling"] is True
    groups = {g["groupName"]: g for g in spec["workerGroupSpecs"]}
    assert set(groups) == {"cpu", "gpu"}
    assert groups["cpu"]["maxReplicas"] > groups["cpu"]["minReplicas"]
    gpu = groups["gpu"]["template"]["spec"]["containers"][0]
    assert gpu["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert gpu["image"].startswith("kiln-worker-cuda:")
    assert groups["cpu"]["template"]["spec"]["containers"][0]["image"].startswith("kiln-worker:")
    default_groups = one(manifests(), "RayCluster")["spec"]["workerGroupSpecs"]
    assert [g["groupName"] for g in default_groups] == ["cpu"]


def test_ray_version_matches_the_images():
    """Ray Client needs the API's Ray to equal the cluster's; both come from RAY_VERSION."""
    _, stages = dockerfile_stages()
    cluster = one(manifests(), "RayCluster")
    assert cluster["spec"]["rayVersion"] == stage_args(stages)["RAY_VERSION"]


def test_monitors_select_what_exists():
    docs = manifests(FULL_VALUES)
    service = one(docs, "Service", "kiln-api")
    monitor = one(docs, "ServiceMonitor")
    pod_monitor = one(docs, "PodMonitor")
    for m in (monitor, pod_monitor):
        check_monitor(m)
        assert m["metadata"]["labels"]["release"] == "monitoring"
    selector = monitor["spec"]["selector"]["matchLabels"]
    assert selector.items() <= service["metadata"]["labels"].items()
    assert monitor["spec"]["endpoints"][0]["port"] in {p["name"] for p in service["spec"]["ports"]}
    assert monitor["spec"]["endpoints"][0]["path"] == "/metrics"
    cluster = one(docs, "RayCluster")
    assert pod_monitor["spec"]["selector"]["matchLabels"] == {
        "ray.io/cluster": cluster["metadata"]["name"]
    }
    for owner, template in pod_templates([cluster]):
        ports = {p["name"] for p in template["spec"]["containers"][0]["ports"]}
        assert "metrics" in ports, owner
    assert not by_kind(manifests(), "ServiceMonitor")


def test_the_ingress_routes_to_the_api():
    docs = manifests(FULL_VALUES)
    ingress = one(docs, "Ingress")
    service = one(docs, "Service", "kiln-api")
    backend = ingress["spec"]["rules"][0]["http"]["paths"][0]["backend"]["service"]
    assert backend["name"] == service["metadata"]["name"]
    assert backend["port"]["name"] in {p["name"] for p in service["spec"]["ports"]}
    assert ingress["spec"]["tls"][0]["secretName"] == "kiln-tls"
    assert not by_kind(manifests(), "Ingress")


def api_container(docs: list[dict]) -> dict:
    deployment = one(docs, "Deployment", "kiln-api")
    return deployment["spec"]["template"]["spec"]["containers"][0]


def test_the_api_runs_kiln_serve_with_production_settings(rendered, monkeypatch):
    name, docs = rendered
    container = api_container(docs)
    assert container["command"] == API_COMMAND
    settings = settings_from(container_environment(container, docs, EXTERNAL_SECRETS), monkeypatch)
    assert settings.environment == "production"
    assert settings.database_url.startswith("postgresql+psycopg://")
    assert settings.store_url.startswith("s3://")
    assert settings.viewer_secret
    jobs = urllib.parse.urlsplit(settings.ray_jobs_address)  # cluster mode: the Jobs API
    cluster = one(docs, "RayCluster")["metadata"]["name"]
    assert jobs.scheme == "http"
    assert jobs.hostname == f"{cluster}-head-svc.{NAMESPACE}.svc"  # KubeRay's head Service
    head_group = one(docs, "RayCluster")["spec"]["headGroupSpec"]
    head = head_group["template"]["spec"]["containers"][0]
    assert {"name": "dashboard", "containerPort": jobs.port} in head["ports"]
    assert head_group["rayStartParams"]["dashboard-host"] == "0.0.0.0"


def test_every_kiln_variable_the_chart_sets_is_one_the_code_reads(rendered):
    name, docs = rendered
    known = known_kiln_variables()
    seen = set()
    for configmap in by_kind(docs, "ConfigMap"):
        seen |= set(configmap.get("data", {}))
    for secret in by_kind(docs, "Secret"):
        seen |= set(secret.get("stringData", {}))
    for _, template in pod_templates(docs):
        for container in template["spec"]["containers"]:
            seen |= {v["name"] for v in container.get("env", [])}
    kiln = {v for v in seen if v.startswith("KILN_")}
    assert {"KILN_ENVIRONMENT", "KILN_STORE_URL", "KILN_RAY_JOBS_ADDRESS"} <= kiln
    assert kiln <= known, f"KILN_ variables nothing reads: {sorted(kiln - known)}"


def test_ray_nodes_reach_the_store_as_the_api_does(rendered):
    name, docs = rendered
    s3 = ("KILN_STORE_URL", "KILN_S3_ENDPOINT_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY")
    s3 += ("RAY_AUTH_TOKEN",)  # and the cluster's: the API's Jobs API client needs it too
    api = container_environment(api_container(docs), docs, EXTERNAL_SECRETS)
    want = {v: api.get(v) for v in s3}
    assert want["KILN_STORE_URL"] and len(want["RAY_AUTH_TOKEN"]) >= 32
    for owner, template in pod_templates(by_kind(docs, "RayCluster")):
        node = container_environment(template["spec"]["containers"][0], docs, EXTERNAL_SECRETS)
        assert {v: node.get(v) for v in s3} == want, owner


def test_bundled_services_wire_up():
    docs = manifests()
    api = container_environment(api_container(docs), docs, {})
    database = urllib.parse.urlsplit(api["KILN_DATABASE_URL"])
    postgres = one(docs, "Service", "kiln-postgresql")
    assert database.hostname == postgres["metadata"]["name"] and database.port == 5432
    assert database.password == one(docs, "Secret")["stringData"]["POSTGRES_PASSWORD"]
    assert api["KILN_S3_ENDPOINT_URL"] == "http://kiln-minio:9000"
    assert api["KILN_STORE_URL"] == "s3://kiln"
    job = one(docs, "Job", "kiln-minio-bucket")
    script = job["spec"]["template"]["spec"]["containers"][0]["command"][2]
    assert 'mb --ignore-existing "kiln/kiln"' in script
    assert "post-install" in job["metadata"]["annotations"]["helm.sh/hook"]


def test_external_services_leave_the_bundled_ones_out():
    docs = manifests(EXTERNAL_VALUES)
    assert not by_kind(docs, "StatefulSet") and not by_kind(docs, "Job")
    api = api_container(docs)
    database = next(v for v in api["env"] if v["name"] == "KILN_DATABASE_URL")
    assert database["valueFrom"]["secretKeyRef"] == {"name": "kiln-database", "key": "url"}
    environment = container_environment(api, docs, EXTERNAL_SECRETS)
    assert environment["KILN_STORE_URL"] == "s3://scenes/kiln"
    assert "KILN_S3_ENDPOINT_URL" not in environment  # AWS: boto3's own endpoint
    assert "AWS_ACCESS_KEY_ID" not in environment  # IRSA, through the service account
    account = one(docs, "ServiceAccount")
    assert "eks.amazonaws.com/role-arn" in account["metadata"]["annotations"]


def test_an_external_database_must_be_named():
    with pytest.raises(helm().HelmError, match="database.url or database.existingSecret"):
        render_chart({"postgresql": {"enabled": False}})


def test_generated_secrets_differ_and_given_ones_are_kept():
    secret = one(manifests(), "Secret")["stringData"]
    assert len(secret["KILN_VIEWER_SECRET"]) >= 32
    assert secret["RAY_AUTH_TOKEN"] != secret["KILN_VIEWER_SECRET"]
    assert secret["MINIO_ROOT_PASSWORD"] != secret["POSTGRES_PASSWORD"]
    given = {"kiln": {"viewerSecret": "v" * 40}, "postgresql": {"auth": {"password": "p@ss/w"}}}
    secret = one(manifests(given), "Secret")["stringData"]
    assert secret["KILN_VIEWER_SECRET"] == "v" * 40
    url = urllib.parse.urlsplit(secret["KILN_DATABASE_URL"])
    assert urllib.parse.unquote(url.password) == "p@ss/w"  # quoted in the URL


def test_the_values_schema_refuses_misspelt_and_bad_values():
    with pytest.raises(helm().HelmError, match="maxReplica"):
        render_chart({"ray": {"cpuWorkers": {"maxReplica": 3}}})
    with pytest.raises(helm().HelmError, match="upscalingMode"):
        render_chart({"ray": {"autoscaler": {"upscalingMode": "Fast"}}})
    with pytest.raises(helm().HelmError, match="url"):
        render_chart({"postgresql": {"enabled": False}, "database": {"url": "sqlite:///x.db"}})
