"""`/metrics`: scraped before and after requests, the numbers move by what happened. Stage
durations and queue wait need a driver: the end-to-end test checks those."""

import hashlib

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from services.api.app import create_app
from tests.services.test_api import auth, jpeg, keys, make_settings, new_job, put_files


def scrape(client) -> dict[tuple, float]:
    """{(sample name, sorted label pairs): value} of one scrape."""
    response = client.get("/metrics")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain")
    return {
        (sample.name, tuple(sorted(sample.labels.items()))): sample.value
        for family in text_string_to_metric_families(response.text)
        for sample in family.samples
    }


def value(samples, name, **labels) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


@pytest.fixture
def api(tmp_path):
    settings = make_settings(tmp_path)
    token, other, _ = keys(settings)
    with TestClient(create_app(settings, dispatch=False)) as client:
        yield client, token, other


def test_jobs_by_state_follow_the_database(api):
    client, token, _ = api
    before = scrape(client)
    assert all(value(before, "kiln_jobs", state=s) == 0 for s in ("uploading", "cancelled"))
    jobs = [new_job(client, token) for _ in range(3)]
    client.post(f"/v1/jobs/{jobs[0]['id']}/cancel", headers=auth(token))
    after = scrape(client)
    assert value(after, "kiln_jobs", state="uploading") == 2
    assert value(after, "kiln_jobs", state="cancelled") == 1
    assert value(after, "kiln_jobs", state="succeeded") == 0


def test_upload_bytes_count_each_way_in(api):
    client, token, _ = api
    job = new_job(client, token)
    photos = {"a.jpg": jpeg(0), "b.jpg": jpeg(1)}
    before = scrape(client)
    assert put_files(client, token, job["id"], photos).status_code == 200
    data = jpeg(2, (640, 480))
    body = {"name": "c.jpg", "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    upload = client.post(f"/v1/jobs/{job['id']}/uploads", json=body, headers=auth(token)).json()
    chunk = client.put(f"{upload['links']['self']}/chunks/0", content=data, headers=auth(token))
    assert chunk.status_code == 200
    refused = put_files(client, token, job["id"], {"bad.jpg": b"text"})
    assert refused.status_code == 422
    after = scrape(client)
    multipart = value(after, "kiln_upload_bytes_total", via="multipart") - value(
        before, "kiln_upload_bytes_total", via="multipart"
    )
    assert multipart == sum(map(len, photos.values()))  # the refused file counts nothing
    assert value(after, "kiln_upload_bytes_total", via="chunked") == len(data)


def test_http_latency_and_errors_by_route_template(api):
    client, token, other = api
    job = new_job(client, token)
    for _ in range(2):
        assert client.get(f"/v1/jobs/{job['id']}", headers=auth(token)).status_code == 200
    assert client.get(f"/v1/jobs/{job['id']}", headers=auth(other)).status_code == 404
    assert client.get("/v1/jobs").status_code == 401
    assert client.get("/no/such/path").status_code == 404
    samples = scrape(client)
    route = {"method": "GET", "route": "/v1/jobs/{job_id}"}
    assert value(samples, "kiln_http_request_duration_seconds_count", **route) == 3
    assert value(samples, "kiln_http_request_duration_seconds_sum", **route) > 0
    assert value(samples, "kiln_http_errors_total", status="404", **route) == 1
    assert value(samples, "kiln_http_errors_total", method="GET", route="/v1/jobs", status="401")
    unmatched = {"method": "GET", "route": "unmatched", "status": "404"}
    assert value(samples, "kiln_http_errors_total", **unmatched) == 1
    created = {"method": "POST", "route": "/v1/jobs"}
    assert value(samples, "kiln_http_request_duration_seconds_count", **created) == 1
    assert value(samples, "kiln_http_errors_total", status="200", **route) == 0
