"""Schemathesis against the app's own OpenAPI spec: generated requests to every operation,
with a valid API key and a real job, answer no 5xx and match the documented schemas.

Bounded: `EXAMPLES` cases per operation, in process (ASGI), on SQLite and a directory store.
"""

import hashlib

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance

from services.api.app import create_app
from tests.services.test_api import jpeg, keys, make_settings

EXAMPLES = 10


@pytest.fixture
def service(tmp_path):
    """(schema, client, API key) of a fresh app."""
    app_settings = make_settings(tmp_path)
    token, _, _ = keys(app_settings)
    app = create_app(app_settings, dispatch=False)
    with TestClient(app) as client:
        yield schemathesis.openapi.from_asgi("/openapi.json", app), client, token


def a_job(client: TestClient, token: str) -> dict[str, str]:
    """Path parameters that exist: a new job with a photo and a chunked upload open."""
    headers = {"Authorization": f"Bearer {token}"}
    job = client.post("/v1/jobs", json={"preset": "tiny"}, headers=headers).json()
    files = [("files", ("a.jpg", jpeg(0), "image/jpeg"))]
    client.put(f"/v1/jobs/{job['id']}/files", files=files, headers=headers)
    photo = jpeg(1)
    body = {"name": "b.jpg", "size": len(photo), "sha256": hashlib.sha256(photo).hexdigest()}
    upload = client.post(f"/v1/jobs/{job['id']}/uploads", json=body, headers=headers).json()
    return {"job_id": job["id"], "upload_id": upload["id"], "path": "upload/a.jpg"}


def test_no_server_errors_and_responses_match_the_spec(service):
    schema, client, token = service
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 15
    statuses = {}
    for operation in operations:
        statuses[operation.label] = check_operation(operation, client, token)
    # the real job's handlers were reached, not only their 404s
    assert 200 in statuses["GET /v1/jobs/{job_id}/uploads/{upload_id}"]
    assert 200 in statuses["GET /v1/jobs/{job_id}/artifacts/{path}"]


def check_operation(operation, client: TestClient, token: str) -> set[int]:
    seen: set[int] = set()

    @given(case=operation.as_strategy())
    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    def generated(case):
        if case.path_parameters:
            real = a_job(client, token)
            case.path_parameters.update(
                {name: real[name] for name in case.path_parameters if name in real}
            )
        response = case.call_and_validate(
            headers={"Authorization": f"Bearer {token}"},
            checks=[not_a_server_error, response_schema_conformance],
        )
        seen.add(response.status_code)

    generated()
    return seen


def test_numbers_past_what_a_database_holds_are_refused(service):
    _, client, token = service
    headers = {"Authorization": f"Bearer {token}"}
    huge = client.get(f"/v1/jobs?offset={10**20}", headers=headers)
    assert huge.status_code == 422
