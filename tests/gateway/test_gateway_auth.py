"""Authentication and authorisation on every route, sessions on a controllable clock, keys, rate limits,
user administration. Runs on SQLite, MariaDB and PostgreSQL (the `gw` fixture)."""

from __future__ import annotations

import re

import pytest

from services.gateway.app import ADMIN_PREFIX, PUBLIC_ROUTES
from tests.support.gateway import METRICS_TOKEN

PATH_PARAMETERS = {
    "job_id": "0" * 32,
    "folder": "1_2024-03-01_12-00-00",
    "name": "q0_x.jpg",
    "key_id": "999999",
    "user_id": "999999",
    "city": "turin",
}
WRONG_KEY = "vpr_00000000_" + "A" * 43


def every_route(gw) -> list[tuple[str, str]]:
    """(method, concrete path) of every operation the app documents: new routes are covered automatically."""
    routes = []
    for path, operations in gw.app.openapi()["paths"].items():
        concrete = re.sub(r"\{(\w+)\}", lambda m: PATH_PARAMETERS[m.group(1)], path)
        routes += [(method.upper(), path, concrete) for method in operations]
    assert len(routes) > 25
    return routes


def call(gw, method: str, path: str, headers: dict | None = None):
    return gw.client.request(method, path, headers=headers or {})


def test_every_protected_route_refuses_missing_wrong_and_revoked_keys(gw):
    user = gw.user()
    revoked = gw.user()
    admin = gw.user("admin")
    assert call(gw, "DELETE", f"/api/v1/me/keys/{revoked.key_id}", revoked.headers).json()["revoked"]
    # A disabled user's key is refused too.
    disabled = gw.user()
    assert call(gw, "POST", f"/api/v1/admin/users/{disabled.id}/disable", admin.headers).status_code == 200
    protected = [(m, p, c) for m, p, c in every_route(gw) if (m, p) not in PUBLIC_ROUTES]
    assert len(protected) >= 20
    for method, template, path in protected:
        for label, headers in (
            ("no key", {}),
            ("wrong key", {"X-API-Key": WRONG_KEY}),
            ("malformed key", {"X-API-Key": "hello"}),
            ("revoked key", revoked.headers),
            ("disabled user", disabled.headers),
            ("bad bearer", {"Authorization": "Bearer x"}),
            ("unknown session", {"Cookie": f"{gw.settings.session_cookie}=forged"}),
        ):
            response = call(gw, method, path, headers)
            assert response.status_code == 401, (method, template, label, response.text)
            assert response.json()["error"]["code"] == "unauthenticated"
        if template.startswith(ADMIN_PREFIX):
            refused = call(gw, method, path, user.headers)
            assert refused.status_code == 403, (method, template, refused.text)
            assert call(gw, method, path, admin.headers).status_code not in (401, 403), (method, template)
        else:
            assert call(gw, method, path, user.headers).status_code not in (401, 403), (method, template)
    # The key also works as a Bearer token and in the query string (apiKey or APIKey).
    assert call(gw, "GET", "/api/v1/me", {"Authorization": f"Bearer {user.key}"}).json()["id"] == user.id
    assert call(gw, "GET", f"/api/v1/me?APIKey={user.key}").json()["id"] == user.id


def test_public_routes_answer_without_credentials(gw):
    for method, path in PUBLIC_ROUTES:
        if path == "/api/v1/auth/login":
            continue
        # /metrics needs no user's key, but its own token (tests/gateway/test_gateway_clients.py)
        headers = {"Authorization": f"Bearer {METRICS_TOKEN}"} if path == "/metrics" else None
        assert call(gw, method, path, headers).status_code in (200, 204), (method, path)


def test_session_slides_and_expires_after_five_idle_minutes(gw):
    user = gw.user()
    cookie = gw.login(user)
    assert call(gw, "GET", "/api/v1/me", cookie).json()["via"] == "session"
    for _ in range(3):  # activity every 4m59s keeps it alive well past 5 minutes in total
        gw.clock.advance(299)
        assert call(gw, "GET", "/api/v1/me", cookie).status_code == 200
    admin = gw.user("admin")
    users = {u["id"]: u for u in call(gw, "GET", "/api/v1/admin/users", admin.headers).json()["users"]}
    assert users[user.id]["active_sessions"] == 1
    gw.clock.advance(301)
    expired = call(gw, "GET", "/api/v1/me", cookie)
    assert expired.status_code == 401 and "expired" in expired.json()["error"]["message"]
    assert call(gw, "GET", "/api/v1/me", cookie).status_code == 401  # and it stays gone
    users = {u["id"]: u for u in call(gw, "GET", "/api/v1/admin/users", admin.headers).json()["users"]}
    assert users[user.id]["active_sessions"] == 0


def test_disabling_a_user_ends_their_session_at_once(gw):
    user, admin = gw.user(), gw.user("admin")
    cookie = gw.login(user)
    before = call(gw, "GET", "/api/v1/admin/sessions", admin.headers).json()["active_sessions"]
    assert call(gw, "GET", "/api/v1/me", cookie).status_code == 200
    assert call(gw, "POST", f"/api/v1/admin/users/{user.id}/disable", admin.headers).json()["disabled"]
    assert call(gw, "GET", "/api/v1/me", cookie).status_code == 401  # no clock movement needed
    assert call(gw, "GET", "/api/v1/me", user.headers).status_code == 401
    assert call(gw, "GET", "/api/v1/admin/sessions", admin.headers).json()["active_sessions"] == before - 1
    login = gw.client.post("/api/v1/auth/login", json={"username": user.username, "password": user.password})
    assert login.status_code == 401
    assert call(gw, "POST", f"/api/v1/admin/users/{user.id}/enable", admin.headers).status_code == 200
    assert call(gw, "GET", "/api/v1/me", user.headers).status_code == 200
    assert call(gw, "GET", "/api/v1/me", cookie).status_code == 401  # the old session does not come back


def test_the_n_plus_first_login_in_a_window_is_rate_limited(gw):
    user = gw.user()
    limit = gw.settings.login_rate_limit
    for attempt in range(limit):
        password = user.password if attempt % 2 else "wrong password!"
        response = gw.client.post("/api/v1/auth/login", json={"username": user.username, "password": password})
        assert response.status_code == (200 if attempt % 2 else 401)
    gw.client.cookies.clear()
    limited = gw.client.post("/api/v1/auth/login", json={"username": user.username, "password": user.password})
    assert limited.status_code == 429 and limited.json()["error"]["code"] == "rate_limited"
    retry_after = int(limited.headers["retry-after"])
    assert 1 <= retry_after <= gw.settings.login_rate_window_s
    other = gw.user()  # per login: another username is not affected
    assert (
        gw.client.post("/api/v1/auth/login", json={"username": other.username, "password": other.password}).status_code
        == 200
    )
    gw.clock.advance(retry_after)
    assert (
        gw.client.post("/api/v1/auth/login", json={"username": user.username, "password": user.password}).status_code
        == 200
    )
    gw.client.cookies.clear()


def test_api_keys_are_shown_once_listed_without_secret_and_record_last_use(gw):
    user = gw.user()
    assert call(gw, "POST", "/api/v1/me/keys", user.headers).json()["name"] == "key"  # the body is optional
    created = gw.client.post("/api/v1/me/keys", headers=user.headers, json={"name": "laptop"}).json()
    assert created["key"].startswith(created["prefix"] + "_")
    listed = call(gw, "GET", "/api/v1/me/keys", user.headers).json()["keys"]
    assert all("key" not in k for k in listed) and "laptop" in [k["name"] for k in listed]
    laptop = next(k for k in listed if k["name"] == "laptop")
    assert laptop["last_used_at"] is None
    assert call(gw, "GET", "/api/v1/me", {"X-API-Key": created["key"]}).status_code == 200
    laptop = next(k for k in call(gw, "GET", "/api/v1/me/keys", user.headers).json()["keys"] if k["name"] == "laptop")
    assert laptop["last_used_at"] == gw.clock().isoformat() + "Z"
    other = gw.user()
    assert call(gw, "DELETE", f"/api/v1/me/keys/{laptop['id']}", other.headers).status_code == 404
    admin = gw.user("admin")
    assert call(gw, "DELETE", f"/api/v1/admin/keys/{laptop['id']}", admin.headers).json()["revoked"]
    assert call(gw, "GET", "/api/v1/me", {"X-API-Key": created["key"]}).status_code == 401


def test_an_admin_creates_a_key_for_a_user_shown_once(gw):
    admin, user = gw.user("admin"), gw.user()
    created = gw.client.post(f"/api/v1/admin/users/{user.id}/keys", headers=admin.headers, json={"name": "ops"})
    assert created.status_code == 201
    key = created.json()["key"]
    assert call(gw, "GET", "/api/v1/me", {"X-API-Key": key}).json()["username"] == user.username
    listed = call(gw, "GET", f"/api/v1/admin/users/{user.id}/keys", admin.headers).json()["keys"]
    assert "ops" in [k["name"] for k in listed] and all("key" not in k for k in listed)
    assert gw.client.post(f"/api/v1/admin/users/{user.id}/keys", headers=user.headers).status_code == 403
    missing = gw.client.post("/api/v1/admin/users/999999/keys", headers=admin.headers)
    assert missing.status_code == 404 and missing.json()["error"]["field"] == "user_id"


def test_admins_manage_users_and_users_change_their_password(gw):
    admin = gw.user("admin")
    created = gw.client.post(
        "/api/v1/admin/users",
        headers=admin.headers,
        json={"username": "carla.r", "password": "a long password", "role": "user"},
    )
    if created.status_code == 409:  # a rerun on the same database
        pytest.skip("user exists from an earlier run")
    assert created.status_code == 201, created.text
    carla = created.json()
    duplicate = gw.client.post(
        "/api/v1/admin/users", headers=admin.headers, json={"username": "carla.r", "password": "a long password"}
    )
    assert duplicate.status_code == 409 and duplicate.json()["error"]["field"] == "username"
    short = gw.client.post("/api/v1/admin/users", headers=admin.headers, json={"username": "dan", "password": "x"})
    assert short.status_code == 400 and short.json()["error"]["field"] == "password"
    bad_role = gw.client.post(
        "/api/v1/admin/users",
        headers=admin.headers,
        json={"username": "erin", "password": "a long password", "role": "root"},
    )
    assert bad_role.status_code == 400 and "admin, user" in bad_role.json()["error"]["message"]

    from tests.support.gateway import GatewayUser

    session = gw.login(GatewayUser(carla["id"], "carla.r", "a long password", "", 0, "user"))
    changed = gw.client.post(
        "/api/v1/me/password",
        headers=session,
        json={"current_password": "wrong one!", "new_password": "another long one"},
    )
    assert changed.status_code == 403 and changed.json()["error"]["field"] == "current_password"
    assert (
        gw.client.post(
            "/api/v1/me/password",
            headers=session,
            json={"current_password": "a long password", "new_password": "another long one"},
        ).status_code
        == 200
    )
    assert call(gw, "GET", "/api/v1/me", session).status_code == 401  # a new password ends old sessions
    session = gw.login(GatewayUser(carla["id"], "carla.r", "another long one", "", 0, "user"))
    assert (
        gw.client.post(
            f"/api/v1/admin/users/{carla['id']}/password", headers=admin.headers, json={"password": "reset by admin"}
        ).status_code
        == 200
    )
    assert call(gw, "GET", "/api/v1/me", session).status_code == 401
    searches = call(gw, "GET", f"/api/v1/admin/users/{carla['id']}/searches", admin.headers).json()
    assert searches == {"searches": []}
    assert call(gw, "DELETE", f"/api/v1/admin/users/{carla['id']}", admin.headers).status_code == 200
    assert (
        gw.client.post("/api/v1/auth/login", json={"username": "carla.r", "password": "reset by admin"}).status_code
        == 401
    )
    assert call(gw, "DELETE", f"/api/v1/admin/users/{carla['id']}", admin.headers).status_code == 404


def test_logout_ends_the_session(gw):
    user = gw.user()
    cookie = gw.login(user)
    assert gw.client.post("/api/v1/auth/logout", headers=cookie).status_code == 204
    assert call(gw, "GET", "/api/v1/me", cookie).status_code == 401
    malformed = gw.client.post("/api/v1/auth/login", content=b"{", headers={"Content-Type": "application/json"})
    assert malformed.status_code == 400


def test_rate_limits_count_in_redis_and_fall_back_to_process_memory():
    import uuid

    from services.gateway.errors import ApiError
    from services.gateway.ratelimit import RateLimiter
    from tests.support.gateway import FakeClock

    clock = FakeClock()
    prefix = f"vpr:gateway:test:{uuid.uuid4().hex[:8]}:"
    shared = RateLimiter(clock, "redis://127.0.0.1:6379/0", prefix)
    if shared.backend != "redis" or not _redis_answers(shared):
        pytest.skip("no Redis at 127.0.0.1:6379")
    replica = RateLimiter(clock, "redis://127.0.0.1:6379/0", prefix)
    for limiter in (shared, replica, shared):  # two replicas share one count
        limiter.hit("requests", "key1", 3, 60)
    with pytest.raises(ApiError) as limited:
        replica.hit("requests", "key1", 3, 60)
    assert limited.value.status == 429 and 1 <= int(limited.value.headers["Retry-After"]) <= 60
    clock.advance(60)
    replica.hit("requests", "key1", 3, 60)  # a new window
    down = RateLimiter(clock, "redis://127.0.0.1:1/0", prefix, timeout_s=0.05, retry_s=60)
    for _ in range(2):
        down.hit("logins", "alice", 2, 60)  # Redis refused: counted in process instead
    assert down.backend == "memory"
    with pytest.raises(ApiError):
        down.hit("logins", "alice", 2, 60)
    for limiter in (shared, replica, down):
        limiter.close()


def _redis_answers(limiter) -> bool:
    try:
        return bool(limiter.redis.ping())
    except Exception:  # noqa: BLE001
        return False


def test_the_gateway_counts_in_redis_when_it_answers(gw):
    assert gw.gateway.limiter.backend in ("redis", "memory")
    if _redis_answers(gw.gateway.limiter):
        assert gw.gateway.limiter.backend == "redis"


def test_usernames_are_one_whatever_their_case(gw):
    import uuid

    import sqlalchemy as sa

    from services.gateway.models import User

    admin = gw.user("admin")
    name = f"Carla.Case-{uuid.uuid4().hex[:6]}"
    body = {"username": name, "password": "a long password"}
    assert gw.client.post("/api/v1/admin/users", headers=admin.headers, json=body).status_code == 201
    for twin in (name.lower(), name.upper(), name.swapcase()):
        duplicate = gw.client.post("/api/v1/admin/users", headers=admin.headers, json={**body, "username": twin})
        assert duplicate.status_code == 409, (twin, duplicate.text)
        error = duplicate.json()["error"]
        assert error["field"] == "username" and "ignore case" in error["message"] and name in error["message"]
    for spelling in (name, name.lower(), name.upper()):  # and one login, whichever case it is typed in
        login = gw.client.post("/api/v1/auth/login", json={"username": spelling, "password": "a long password"})
        assert login.status_code == 200 and login.json()["user"]["username"] == name, spelling
        gw.client.cookies.clear()
    # The database itself refuses the pair, whoever writes it.
    with pytest.raises(sa.exc.IntegrityError), gw.gateway.database.session() as db:
        now = gw.clock()
        db.add(User(username=name.upper(), password_hash="x", role="user", disabled=False, created_at=now,
                    password_changed_at=now))  # fmt: skip
        db.flush()


def test_a_username_with_a_trailing_newline_is_refused():
    from services.gateway.auth import check_username

    assert check_username("admin") == "admin"
    with pytest.raises(ValueError, match="is not allowed"):
        check_username("admin\n")
