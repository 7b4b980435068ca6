"""Errors a hostile client provokes (issue #13): every integer path and query parameter is bounded, so an id
past what the id columns hold (2^31-1 on PostgreSQL and MariaDB) is a 422 naming the field, not a driver's
overflow (SQLite's OverflowError, PostgreSQL's "integer out of range"); and an unexpected exception is a 500
in the envelope carrying the request id the access log shows. Runs on every database."""

from __future__ import annotations

import json
import logging
import re

import pytest

from services.gateway.deps import MAX_ROW_ID

HUGE = "99999999999999999999"  # past 2^64
# A valid value for every parameter the checks below do not aim at.
PATH_VALUES = {"job_id": "0" * 32, "folder": "1_2024-03-01_12-00-00", "name": "q0.jpg", "city": "turin"}
QUERY_VALUES = {"key": "x", "min_lat": "45", "min_lng": "7", "max_lat": "46", "max_lng": "8"}


def integer_parameters(gw) -> list[tuple[str, str, dict]]:
    """(method, path template, parameter) of every integer path or query parameter the app documents."""
    found = []
    for path, operations in gw.app.openapi()["paths"].items():
        for method, operation in operations.items():
            for parameter in operation.get("parameters", []):
                schema = parameter.get("schema", {})
                kinds = {schema.get("type")} | {s.get("type") for s in schema.get("anyOf", [])}
                if "integer" in kinds:
                    found.append((method.upper(), path, parameter))
    return found


def test_every_integer_parameter_is_bounded_in_the_schema(gw):
    parameters = integer_parameters(gw)
    assert {(p["in"], p["name"]) for _, _, p in parameters} >= {("path", "key_id"), ("path", "user_id")}
    for method, path, parameter in parameters:
        schema = parameter["schema"]
        where = (method, path, parameter["name"])
        assert "minimum" in schema and "maximum" in schema, where
        assert schema["maximum"] <= 2**63 - 1, where  # a query limit or size may be wider than a row id


@pytest.mark.parametrize("value", [HUGE, str(MAX_ROW_ID + 1), "0", "-1"])
def test_an_out_of_range_integer_parameter_is_a_422_naming_it(gw, value):
    admin = gw.user("admin")
    checked = 0
    for method, template, parameter in integer_parameters(gw):
        name = parameter["name"]
        if parameter["in"] == "query" and value in ("0", "-1") and parameter["schema"]["minimum"] <= int(value):
            continue
        path = re.sub(
            r"\{(\w+)\}", lambda m: value if m.group(1) == name else PATH_VALUES.get(m.group(1), "1"), template
        )
        params = {k: v for k, v in QUERY_VALUES.items() if k != name}
        if parameter["in"] == "query":
            params[name] = value
        response = gw.client.request(method, path, params=params, headers=admin.headers)
        assert response.status_code == 422, (method, template, name, response.text)
        error = response.json()["error"]
        assert error["code"] == "invalid_argument" and error["field"] == name, (method, template, error)
        checked += 1
    assert checked >= 10


def test_the_largest_row_id_is_a_plain_404(gw):
    user = gw.user()
    response = gw.client.delete(f"/api/v1/me/keys/{MAX_ROW_ID}", headers=user.headers)
    assert response.status_code == 404, response.text


@pytest.fixture
def failing_app(gateway_cluster, tmp_path):
    """A gateway with one more route, which fails as a bug would."""
    from fastapi.testclient import TestClient

    from services.gateway.app import create_app
    from tests.support.gateway import FakeClock, gateway_settings

    settings = gateway_settings(gateway_cluster, f"sqlite:///{tmp_path / 'gateway.db'}", tmp_path)
    app = create_app(settings, clock=FakeClock())

    async def broken():
        raise RuntimeError("a bug on purpose")

    app.add_api_route("/broken", broken, include_in_schema=False)
    with TestClient(app) as client:  # raise_server_exceptions: an exception escaping the app fails the test
        yield client


@pytest.mark.parametrize("incoming", [None, "trace-500"])
def test_an_unexpected_error_is_a_500_with_the_request_id_of_the_access_log(failing_app, caplog, incoming):
    with caplog.at_level(logging.INFO):
        response = failing_app.get("/broken?x=1", headers={"X-Request-ID": incoming} if incoming else {})
    assert response.status_code == 500
    request_id = response.headers["x-request-id"]
    assert request_id == incoming or (incoming is None and len(request_id) == 32)
    error = response.json()["error"]
    assert error["code"] == "internal" and f"quote request id {request_id} " in error["message"]
    [line] = [json.loads(r.getMessage()) for r in caplog.records if r.name == "services.gateway.access"]
    assert line["request_id"] == request_id and line["status"] == 500 and line["path"] == "/broken"
    tracebacks = [r for r in caplog.records if r.exc_info]
    assert len(tracebacks) == 1 and "a bug on purpose" in str(tracebacks[0].exc_info[1])  # logged once


def test_every_error_response_carries_the_request_id(gw):
    user = gw.user()
    for method, path, headers in (
        ("GET", "/no/such/route", {}),
        ("GET", "/api/v1/me", {}),
        ("DELETE", f"/api/v1/me/keys/{HUGE}", user.headers),
    ):
        response = gw.client.request(method, path, headers={**headers, "X-Request-ID": "trace-4xx"})
        assert response.status_code >= 400 and response.headers["x-request-id"] == "trace-4xx", (path, response.text)


# -- small findings -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("extra", [1, 2, 5])
def test_too_many_files_states_the_configured_limit(gw, extra):
    user = gw.user()
    limit = gw.settings.max_files_per_request
    response = gw.search(user, [gw.query_image()[0]] * (limit + extra))
    assert response.status_code == 400, response.text
    error = response.json()["error"]
    assert error["field"] == "files" and f"at most {limit} per request" in error["message"], error
    assert str(limit + 1) not in error["message"]  # Starlette's own wording named the limit plus one


@pytest.mark.parametrize(
    "path, body, secret",
    [
        ("/api/v1/admin/users", {"username": "someone-new", "password": 123456789012345}, "123456789012345"),
        ("/api/v1/admin/users", {"username": "someone-new", "password": True}, "True"),
        ("/api/v1/me/password", {"current_password": 98765432109876, "new_password": "x" * 12}, "98765432109876"),
        ("/api/v1/me/password", {"current_password": "x" * 12, "new_password": 55555555555}, "55555555555"),
    ],
)
def test_a_422_never_echoes_a_secret_field(gw, path, body, secret):
    admin = gw.user("admin")
    response = gw.client.post(path, headers=admin.headers, json=body)
    assert response.status_code == 422, response.text
    assert response.json()["error"]["field"] in body and secret not in response.text


def test_a_422_still_echoes_what_is_not_secret(gw):
    admin = gw.user("admin")
    response = gw.client.post("/api/v1/admin/users", headers=admin.headers, json={"username": 4242, "password": "x"})
    assert response.status_code == 422 and response.json()["error"]["field"] == "username"
    assert "(got 4242)" in response.json()["error"]["message"]
    limit = gw.client.get("/api/v1/me/searches?limit=lots", headers=admin.headers)
    assert limit.status_code == 422 and "(got 'lots')" in limit.json()["error"]["message"]
