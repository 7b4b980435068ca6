"""Every route of the gateway, enumerated from its route table, answered as expected for an anonymous
caller, the resource's owner (a user), another user and an admin. A route added without an expectation
here fails the test, so nobody can add a route and forget who may call it.

Each (route, caller) gets fresh resources (an owner with a second key, a saved search, an async job), so
a call that changes state (a DELETE) never decides another's answer. Authentication is the API key; the
web pages and the session routes are the same for a key as for a cookie (test_gateway_auth covers both).
"""

from __future__ import annotations

import pytest
from fastapi.routing import APIRoute
from starlette.routing import Mount, Route

from tests.support.gateway import PASSWORD

SQLITE_ONLY = pytest.mark.parametrize("gateway_databases", ["sqlite"], indirect=True)
CALLERS = ("anonymous", "owner", "other", "admin")
OTHER_PASSWORD = "a different long password"

# (method, path) -> the status for (anonymous, owner, other user, admin). "owner" is the user whose
# resource the path names (their key, saved search, job, account); for routes without one it is any user.
EXPECTED = {
    ("GET", "/openapi.json"): (200, 200, 200, 200),
    ("GET", "/docs"): (200, 200, 200, 200),
    ("GET", "/docs/oauth2-redirect"): (200, 200, 200, 200),
    ("GET", "/redoc"): (200, 200, 200, 200),
    ("GET", "/healthz"): (200, 200, 200, 200),
    ("GET", "/readyz"): (200, 200, 200, 200),
    ("GET", "/metrics"): (401, 401, 401, 401),  # no token set, and the test client is no direct loopback peer
    ("POST", "/api/v1/auth/login"): (200, 200, 200, 200),
    ("POST", "/api/v1/auth/logout"): (204, 204, 204, 204),
    ("POST", "/api/v1/search"): (401, 200, 200, 200),
    ("GET", "/api/v1/search/jobs/{job_id}"): (401, 200, 404, 200),
    ("POST", "/api/v1/searchengine/search/uploadAndProcessSet"): (401, 200, 200, 200),
    ("GET", "/predictions/{folder}/{name}"): (401, 200, 404, 200),
    ("GET", "/api/v1/cities"): (401, 200, 200, 200),
    ("GET", "/api/v1/gallery/{city}/items/image"): (401, 200, 200, 200),
    ("GET", "/api/v1/gallery/{city}/items/thumbnail"): (401, 200, 200, 200),
    ("GET", "/api/v1/gallery/points"): (401, 200, 200, 200),
    ("POST", "/api/v1/embed"): (401, 200, 200, 200),
    ("GET", "/api/v1/me"): (401, 200, 200, 200),
    ("POST", "/api/v1/me/password"): (401, 200, 403, 403),  # the owner's password is not the others' own
    ("GET", "/api/v1/me/keys"): (401, 200, 200, 200),
    ("POST", "/api/v1/me/keys"): (401, 201, 201, 201),
    ("DELETE", "/api/v1/me/keys/{key_id}"): (401, 200, 404, 404),  # only its owner, even an admin uses admin/
    ("GET", "/api/v1/me/searches"): (401, 200, 200, 200),
    ("GET", "/api/v1/admin/users"): (401, 403, 403, 200),
    ("POST", "/api/v1/admin/users"): (401, 403, 403, 201),
    ("POST", "/api/v1/admin/users/{user_id}/disable"): (401, 403, 403, 200),
    ("POST", "/api/v1/admin/users/{user_id}/enable"): (401, 403, 403, 200),
    ("DELETE", "/api/v1/admin/users/{user_id}"): (401, 403, 403, 200),
    ("POST", "/api/v1/admin/users/{user_id}/password"): (401, 403, 403, 200),
    ("GET", "/api/v1/admin/users/{user_id}/keys"): (401, 403, 403, 200),
    ("POST", "/api/v1/admin/users/{user_id}/keys"): (401, 403, 403, 201),
    ("DELETE", "/api/v1/admin/keys/{key_id}"): (401, 403, 403, 200),
    ("GET", "/api/v1/admin/users/{user_id}/searches"): (401, 403, 403, 200),
    ("GET", "/api/v1/admin/searches"): (401, 403, 403, 200),
    ("GET", "/api/v1/admin/sessions"): (401, 403, 403, 200),
    ("POST", "/api/v1/admin/maintenance/sweep"): (401, 403, 403, 200),
    ("GET", "/static"): (307, 307, 307, 307),  # the mount redirects to /static/; its files are public
    ("GET", "/login"): (200, 200, 200, 200),
    ("GET", "/"): (200, 200, 200, 200),
    # The pages are public shells with no data (services/gateway/web.py): their scripts read the API, whose
    # answers above decide what a caller sees, and a 401 there sends the browser to /login.
    ("GET", "/search"): (200, 200, 200, 200),
    ("GET", "/results"): (200, 200, 200, 200),
    ("GET", "/account"): (200, 200, 200, 200),
    ("GET", "/admin"): (200, 200, 200, 200),
    ("GET", "/index.html"): (307, 307, 307, 307),  # the thesis's address of the page: redirected to /
    ("GET", "/api/v1/demo/queries"): (401, 404, 404, 404),  # no demo data in the test: no name is a demo query
}


def route_table(app) -> list[tuple[str, str]]:
    """(method, path) of every route and mount, through included routers (HEAD is GET's shadow)."""

    def walk(routes):
        for route in routes:
            inner = getattr(route, "original_router", None)
            if inner is not None:
                yield from walk(inner.routes)
            else:
                yield route

    table = []
    for route in walk(app.routes):
        if isinstance(route, Mount):
            table.append(("GET", route.path))
        elif isinstance(route, (APIRoute, Route)):
            table += [(method, route.path) for method in sorted(route.methods - {"HEAD"})]
    return table


def test_every_route_has_an_expectation(gw):
    table = route_table(gw.app)
    missing = sorted(set(table) - set(EXPECTED))
    assert not missing, f"routes with no expected status per caller: {missing}"
    assert not sorted(set(EXPECTED) - set(table)), "expectations for routes that no longer exist"


def _case(gw, method: str, path: str, caller: str):
    """The request for one caller: headers, the filled path and a body that succeeds for an allowed caller."""
    # the others' passwords differ from the owner's: a route acting on "my" account must not take the owner's
    owner, other, admin = gw.user(), gw.user(password=OTHER_PASSWORD), gw.user("admin", password=OTHER_PASSWORD)
    spare = gw.client.post("/api/v1/me/keys", headers=owner.headers, json={"name": "spare"}).json()
    image, item = gw.query_image("turin", 2)
    files = [("files", ("q.jpg", image, "image/jpeg"))]
    values = {
        "key_id": spare["id"],
        "user_id": owner.id,
        "city": "turin",
    }
    if "{job_id}" in path:
        queued = gw.client.post("/api/v1/search", headers=owner.headers, data={"async": "true"}, files=files)
        assert queued.status_code == 202, queued.text
        values["job_id"] = queued.json()["job_id"]
    if "{folder}" in path:
        saved = gw.search(owner, [image], num_preds_to_save=1).json()
        url = saved["results"][0]["predictions"][0]["url"]
        values["folder"], values["name"] = url.strip("/").split("/")[1:3]
    headers = {"anonymous": {}, "owner": owner.headers, "other": other.headers, "admin": admin.headers}[caller]
    target = path.format(**values)
    kwargs: dict = {"headers": headers}
    if path.endswith("/items/image") or path.endswith("/items/thumbnail"):
        kwargs["params"] = {"key": item["key"]}
    elif path == "/api/v1/demo/queries":
        kwargs["params"] = {"name": "q.jpg"}
    elif path == "/api/v1/gallery/points":
        kwargs["params"] = {"min_lat": 40, "min_lng": 5, "max_lat": 50, "max_lng": 15}
    elif path in ("/api/v1/search", "/api/v1/searchengine/search/uploadAndProcessSet", "/api/v1/embed"):
        kwargs["files"] = files
    elif path == "/api/v1/auth/login":
        kwargs["json"] = {"username": owner.username, "password": PASSWORD}
    elif path == "/api/v1/me/password":
        kwargs["json"] = {"current_password": PASSWORD, "new_password": "another long password"}
    elif path == "/api/v1/admin/users/{user_id}/password":
        kwargs["json"] = {"password": "another long password"}
    elif path in ("/api/v1/me/keys", "/api/v1/admin/users/{user_id}/keys") and method == "POST":
        kwargs["json"] = {"name": "matrix"}
    elif path == "/api/v1/admin/users" and method == "POST":
        kwargs["json"] = {"username": f"new-{owner.username}", "password": "another long password"}
    if path == "/api/v1/searchengine/search/uploadAndProcessSet" and caller != "anonymous":
        kwargs["params"] = {"uid": {"owner": owner.id, "other": other.id, "admin": admin.id}[caller]}
    return method, target, kwargs


@SQLITE_ONLY
@pytest.mark.parametrize("method, path", sorted(EXPECTED), ids=lambda v: v)
def test_each_route_answers_each_caller_as_expected(gw, method, path):
    answers = {}
    for caller in CALLERS:
        method_, target, kwargs = _case(gw, method, path, caller)
        response = gw.client.request(method_, target, follow_redirects=False, **kwargs)
        gw.client.cookies.clear()  # a login must not carry over to the next caller
        answers[caller] = response.status_code
    assert tuple(answers[c] for c in CALLERS) == EXPECTED[(method, path)], answers
