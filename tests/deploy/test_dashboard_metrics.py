"""Every metric the Grafana dashboard queries exists: exported by the API's /metrics (scraped
from a real app) or one of Ray's documented system metrics."""

from __future__ import annotations

import json
import re

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from services.api.app import create_app
from services.settings import Settings
from tests.deploy.deploy_files import REPO

DASHBOARD = REPO / "deploy" / "grafana" / "dashboards" / "kiln.json"

# Ray's system metrics the dashboard may use, as the Ray documentation lists them: "System
# Metrics" (docs.ray.io, ray-observability/reference/system-metrics; Ray 2.x). Ray exports them
# from every node's metrics agent (--metrics-export-port).
RAY_DOCUMENTED_METRICS = {
    "ray_tasks",
    "ray_actors",
    "ray_resources",
    "ray_object_store_memory",
    "ray_placement_groups",
    "ray_node_cpu_utilization",
    "ray_node_cpu_count",
    "ray_node_gpus_utilization",
    "ray_node_gram_used",
    "ray_node_mem_used",
    "ray_node_mem_total",
    "ray_node_disk_usage",
    "ray_node_network_received",
    "ray_node_network_sent",
    "ray_cluster_active_nodes",
}

# What the issue asks the dashboard to show, as the API's metric families (services/metrics.py).
KILN_FAMILIES = {
    "kiln_jobs",  # jobs by state
    "kiln_stage_duration_seconds",  # per-stage timings
    "kiln_queue_wait_seconds",  # queue wait
    "kiln_upload_bytes",  # upload bytes
    "kiln_http_request_duration_seconds",  # HTTP latency
    "kiln_http_errors",  # HTTP errors
}

_SAMPLE_SUFFIXES = {
    "counter": ("_total", "_created"),
    "histogram": ("_bucket", "_sum", "_count", "_created"),
    "summary": ("_sum", "_count", "_created"),
    "gauge": ("",),
}

_PROMQL_WORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "bool"}
_PROMQL_WORDS |= {"and", "or", "unless", "offset", "inf", "nan"}


def metric_names(expr: str) -> set[str]:
    """The metric names a PromQL expression selects: identifiers that are not functions or
    aggregations (followed by "("), label names (in {...} or by/without (...)), keywords,
    or inside strings and range selectors."""
    text = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)  # strings
    text = re.sub(r"\{[^}]*\}", "", text)  # label matchers
    text = re.sub(r"\[[^\]]*\]", "", text)  # ranges, $__rate_interval
    text = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", "", text)
    names = set()
    for match in re.finditer(r"(?<![\w$.])([A-Za-z_:][A-Za-z0-9_:]*)\s*(\()?", text):
        name, call = match.groups()
        if not call and name.lower() not in _PROMQL_WORDS:
            names.add(name)
    return names


def dashboard_queries() -> list[tuple[str, str]]:
    dashboard = json.loads(DASHBOARD.read_text())
    queries = []

    def walk(panels):
        for panel in panels:
            for target in panel.get("targets", []):
                queries.append((panel["title"], target["expr"]))
            walk(panel.get("panels", []))

    walk(dashboard["panels"])
    return queries


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict[str, str]:
    """Sample name -> family type, from /metrics of a real app after one request."""
    data_dir = tmp_path_factory.mktemp("metrics")
    settings = Settings(data_dir=data_dir, database_url=None, store_url=None)
    with TestClient(create_app(settings, dispatch=False)) as client:
        assert client.get("/healthz").status_code == 200
        body = client.get("/metrics").text
    names = {}
    for family in text_string_to_metric_families(body):
        for suffix in _SAMPLE_SUFFIXES.get(family.type, ("",)):
            names[family.name + suffix] = family.type
        for sample in family.samples:
            names[sample.name] = family.type
    return names


def test_the_extractor_finds_metrics_and_only_metrics():
    expr = (
        'histogram_quantile(0.95, sum by (le, route) (rate(a_bucket{status=~"5..",x="y"}[5m])))'
        " / on (route) group_left sum without (instance) (b_total offset 1h) or vector(0)"
    )
    assert metric_names(expr) == {"a_bucket", "b_total"}
    assert metric_names("count(ray_node_cpu_count) > bool 2") == {"ray_node_cpu_count"}


def test_the_scrape_holds_every_kiln_family(exported):
    assert "kiln_http_request_duration_seconds_bucket" in exported  # the request we made
    for family in KILN_FAMILIES:
        assert any(name.startswith(family) for name in exported), family


def test_every_dashboard_metric_is_exported_or_documented(exported):
    queries = dashboard_queries()
    assert len(queries) >= 15
    missing = []
    for title, expr in queries:
        names = metric_names(expr)
        assert names, f"panel {title!r} queries no metric: {expr}"
        for name in names - RAY_DOCUMENTED_METRICS:
            if name not in exported:
                missing.append((title, name))
    assert not missing, f"metrics neither /metrics nor Ray's documentation has: {missing}"


def test_the_dashboard_shows_what_the_issue_asks(exported):
    used = set().union(*(metric_names(expr) for _, expr in dashboard_queries()))
    for family in KILN_FAMILIES:
        assert any(name.startswith(family) for name in used), f"no panel shows {family}"
    assert used & RAY_DOCUMENTED_METRICS, "no panel shows the Ray cluster"


def test_panels_use_the_dashboard_datasource_variable():
    dashboard = json.loads(DASHBOARD.read_text())
    assert [v["name"] for v in dashboard["templating"]["list"]] == ["datasource"]
    for panel in dashboard["panels"]:
        if panel["type"] != "row":
            assert panel["datasource"] == {"type": "prometheus", "uid": "${datasource}"}
    ids = [panel["id"] for panel in dashboard["panels"]]
    assert len(ids) == len(set(ids))
