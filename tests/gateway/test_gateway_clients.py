"""Client addresses (issue #13): login attempts are limited per client address and username together, so an
attacker elsewhere cannot lock the owner out, and X-Forwarded-For is believed from trusted proxies only. What
else depends on where a request came from: the session cookie's Secure flag (HTTPS, directly or as a trusted
proxy says) and who may read /metrics.

Real sockets: the gateway behind uvicorn on 127.0.0.1, as `python -m services.gateway` serves it, and httpx
bound to distinct loopback source addresses (all of 127.0.0.0/8 is local on Linux) as distinct clients. SQLite
and the real Redis for the counts; the database plays no part in what these tests check."""

from __future__ import annotations

import logging

import httpx
import pytest

from services.gateway.forwarded import TrustedProxies, parse_networks
from tests.support.gateway import METRICS_TOKEN, PASSWORD, FakeClock, gateway_settings, serve_app

OWNER, ATTACKER, OTHER = "127.0.0.1", "127.0.0.7", "127.0.0.9"
WRONG = "not the password at all"


class Served:
    def __init__(self, app, url: str):
        self.app, self.url = app, url
        self.gateway = app.state.gateway
        self.settings = self.gateway.settings

    def user(self) -> str:
        import uuid

        username = f"owner-{uuid.uuid4().hex[:8]}"
        with self.gateway.database.session() as db:
            self.gateway.auth.create_user(db, username, PASSWORD)
        return username

    def client(self, source: str) -> httpx.Client:
        return httpx.Client(base_url=self.url, transport=httpx.HTTPTransport(local_address=source), timeout=30)

    def login(self, source: str, username: str, password: str, headers: dict | None = None) -> httpx.Response:
        with self.client(source) as client:
            return client.post(
                "/api/v1/auth/login", json={"username": username, "password": password}, headers=headers or {}
            )


def _serve(gateway_cluster, tmp_path_factory, **overrides):
    from services.gateway.app import create_app

    storage = tmp_path_factory.mktemp("clients")
    settings = gateway_settings(gateway_cluster, f"sqlite:///{storage / 'gateway.db'}", storage, **overrides)
    app = create_app(settings, clock=FakeClock())
    return app, serve_app(app, settings)


@pytest.fixture(scope="module")
def direct(gateway_cluster, tmp_path_factory):
    """A gateway that trusts no proxy (every client is its socket peer) and has no metrics token."""
    app, serving = _serve(gateway_cluster, tmp_path_factory, metrics_token=None)
    with serving as url:
        yield Served(app, url)


@pytest.fixture(scope="module")
def proxied(gateway_cluster, tmp_path_factory):
    """A gateway behind a trusted reverse proxy at 127.0.0.1 (and one in 10.0.0.0/8), with a metrics token."""
    app, serving = _serve(gateway_cluster, tmp_path_factory, trusted_proxies="127.0.0.1, 10.0.0.0/8")
    with serving as url:
        yield Served(app, url)


def _exhaust(served: Served, source: str, username: str, headers=lambda attempt: {}) -> None:
    """Wrong passwords from `source` up to the limit, then the limit answers 429 even for the right one."""
    for attempt in range(served.settings.login_rate_limit):
        name = username.upper() if attempt % 2 else username  # the username counts case-folded
        assert served.login(source, name, WRONG, headers(attempt)).status_code == 401
    limited = served.login(source, username, PASSWORD, headers(-1))
    assert limited.status_code == 429, limited.text
    assert limited.json()["error"]["code"] == "rate_limited" and int(limited.headers["retry-after"]) >= 1


def test_an_attacker_elsewhere_cannot_lock_the_owner_out(direct):
    username = direct.user()
    _exhaust(direct, ATTACKER, username)
    owner = direct.login(OWNER, username, PASSWORD)
    assert owner.status_code == 200, owner.text
    assert owner.json()["user"]["username"] == username
    assert direct.login(OTHER, username, PASSWORD).status_code == 200  # nor anyone else
    assert direct.login(ATTACKER, username, PASSWORD).status_code == 429  # the attacker stays limited


def test_a_spoofed_x_forwarded_for_does_not_escape_the_limit_without_a_trusted_proxy(direct, caplog):
    username = direct.user()
    with caplog.at_level(logging.INFO, logger="services.gateway.access"):
        _exhaust(direct, ATTACKER, username, headers=lambda attempt: {"X-Forwarded-For": f"198.51.100.{attempt + 2}"})
    lines = [r.getMessage() for r in caplog.records if r.name == "services.gateway.access"]
    assert lines and all(f'"client": "{ATTACKER}"' in line for line in lines)  # the socket peer, not the header
    assert direct.login(OWNER, username, PASSWORD).status_code == 200


def test_behind_a_trusted_proxy_the_forwarded_client_is_limited_and_cannot_spoof_its_way_out(proxied, caplog):
    username = proxied.user()
    attacker = "203.0.113.5"
    # The proxy (127.0.0.1) appends the address it saw; what the attacker wrote itself sits left of it and varies.
    with caplog.at_level(logging.INFO, logger="services.gateway.access"):
        _exhaust(
            proxied, OWNER, username, headers=lambda attempt: {"X-Forwarded-For": f"192.0.2.{attempt + 2}, {attacker}"}
        )
    lines = [r.getMessage() for r in caplog.records if r.name == "services.gateway.access"]
    assert lines and all(f'"client": "{attacker}", "peer": "{OWNER}"' in line for line in lines)
    # A second trusted hop (another proxy in 10.0.0.0/8) is skipped: the client is still the attacker.
    assert proxied.login(OWNER, username, PASSWORD, {"X-Forwarded-For": f"{attacker}, 10.0.0.3"}).status_code == 429
    # The owner, elsewhere, through the same proxy, logs in.
    assert proxied.login(OWNER, username, PASSWORD, {"X-Forwarded-For": "198.51.100.20"}).status_code == 200
    # A peer that is not a trusted proxy is its own client, whatever it forwards.
    assert proxied.login(ATTACKER, username, PASSWORD, {"X-Forwarded-For": attacker}).status_code == 200


def test_a_forwarded_chain_of_junk_leaves_the_nearest_trusted_hop_as_the_client(proxied):
    username = proxied.user()
    # Garbage right of the trusted peer: nothing to believe, the proxy itself is the client (and is limited).
    _exhaust(proxied, OWNER, username, headers=lambda attempt: {"X-Forwarded-For": f"1.2.3.4, junk-{attempt}"})
    assert proxied.login(OWNER, username, PASSWORD, {"X-Forwarded-For": "198.51.100.21"}).status_code == 200


def _scope(peer: str | None, headers: dict[str, list[str]] | None = None, scheme: str = "http") -> dict:
    pairs = [(name.encode(), value.encode()) for name, values in (headers or {}).items() for value in values]
    return {"type": "http", "client": (peer, 4711) if peer else None, "headers": pairs, "scheme": scheme}


@pytest.mark.parametrize(
    "peer, headers, client",
    [
        ("203.0.113.1", {"x-forwarded-for": ["1.1.1.1"]}, "203.0.113.1"),  # not a proxy: the header is ignored
        ("10.0.0.2", {"x-forwarded-for": ["1.1.1.1"]}, "1.1.1.1"),
        ("10.0.0.2", {"x-forwarded-for": ["6.6.6.6, 1.1.1.1"]}, "1.1.1.1"),  # right-most untrusted
        ("10.0.0.2", {"x-forwarded-for": ["6.6.6.6", "1.1.1.1, 10.0.0.9"]}, "1.1.1.1"),  # several headers, in order
        ("10.0.0.2", {"x-forwarded-for": ["10.0.0.8, 10.0.0.9"]}, "10.0.0.8"),  # all trusted: the farthest
        ("10.0.0.2", {}, "10.0.0.2"),  # no header: the proxy itself
        ("10.0.0.2", {"x-forwarded-for": ["1.1.1.1, garbage"]}, "10.0.0.2"),
        ("10.0.0.2", {"x-forwarded-for": ["1.1.1.1:4711"]}, "1.1.1.1"),
        ("10.0.0.2", {"x-forwarded-for": ["[2001:db8::1]:443"]}, "2001:db8::1"),
        ("::ffff:10.0.0.2", {"x-forwarded-for": ["1.1.1.1"]}, "1.1.1.1"),  # IPv4-mapped peer
        ("2001:db8:f::1", {"x-forwarded-for": ["2001:db8::7"]}, "2001:db8::7"),
        ("testclient", {"x-forwarded-for": ["1.1.1.1"]}, "testclient"),  # not an address: never trusted
        (None, {}, "unknown"),
    ],
)
def test_the_client_is_the_right_most_untrusted_forwarded_address(peer, headers, client):
    proxies = TrustedProxies(parse_networks(["10.0.0.0/8", "2001:db8:f::/48"]))
    assert proxies.origin(_scope(peer, headers)).client == client


def test_forwarded_proto_is_believed_from_a_trusted_proxy_only():
    proxies = TrustedProxies(parse_networks(["10.0.0.2"]))
    https = {"x-forwarded-proto": ["https"]}
    assert proxies.origin(_scope("10.0.0.2", https)).https
    assert not proxies.origin(_scope("203.0.113.1", https)).https
    assert not proxies.origin(_scope("10.0.0.2", {"x-forwarded-proto": ["https, http"]})).https  # the nearest
    assert proxies.origin(_scope("203.0.113.1", scheme="https")).https  # TLS to the gateway itself
    assert not proxies.origin(_scope("10.0.0.2", {"x-forwarded-proto": ["http"]}, scheme="https")).https


def test_an_ipv6_client_is_limited_by_its_64():
    from services.gateway.forwarded import rate_limit_client

    origin = TrustedProxies().origin(_scope("2001:db8:1:2:aaaa::1"))
    assert rate_limit_client(origin) == "2001:db8:1:2::/64"
    assert rate_limit_client(TrustedProxies().origin(_scope("127.0.0.7"))) == "127.0.0.7"


@pytest.mark.parametrize("value", ["10.0.0.0/8,nonsense", "300.1.1.1", "10.0.0.0/33"])
def test_a_bad_trusted_proxy_names_the_variable_and_the_entry(value):
    from services.gateway.config import GatewaySettings
    from services.settings import SettingsError, load_settings

    with pytest.raises(SettingsError) as error:
        load_settings(GatewaySettings, trusted_proxies=value)
    assert "VPR_GATEWAY_TRUSTED_PROXIES" in str(error.value) and "CIDR" in str(error.value)


def test_trusted_proxies_come_from_the_environment_as_a_comma_list(monkeypatch):
    from services.gateway.config import GatewaySettings
    from services.settings import load_settings

    monkeypatch.setenv("VPR_GATEWAY_TRUSTED_PROXIES", "10.1.2.3, 192.168.0.0/16,::1")
    assert load_settings(GatewaySettings).trusted_proxies == ("10.1.2.3/32", "192.168.0.0/16", "::1/128")


# -- the session cookie's Secure flag ----------------------------------------------------------------------
def _cookie(response: httpx.Response, settings) -> str:
    assert response.status_code == 200, response.text
    [cookie] = [v for k, v in response.headers.multi_items() if k == "set-cookie"]
    assert cookie.startswith(settings.session_cookie + "=") and "HttpOnly" in cookie and "SameSite=strict" in cookie
    return cookie


def _secure(cookie: str) -> bool:
    return "secure" in [part.strip().lower() for part in cookie.split(";")]


def test_the_cookie_is_secure_when_a_trusted_proxy_says_https(proxied):
    username = proxied.user()
    https = {"X-Forwarded-For": "198.51.100.30", "X-Forwarded-Proto": "https"}
    assert _secure(_cookie(proxied.login(OWNER, username, PASSWORD, https), proxied.settings))
    http = {"X-Forwarded-For": "198.51.100.30", "X-Forwarded-Proto": "http"}
    assert not _secure(_cookie(proxied.login(OWNER, username, PASSWORD, http), proxied.settings))
    # An untrusted peer saying https is not believed: over plain HTTP the browser would drop a Secure cookie.
    assert not _secure(_cookie(proxied.login(ATTACKER, username, PASSWORD, https), proxied.settings))


def test_the_cookie_is_not_secure_over_plain_http_whatever_the_client_says(direct):
    username = direct.user()
    assert not _secure(_cookie(direct.login(OWNER, username, PASSWORD), direct.settings))
    spoofed = direct.login(OWNER, username, PASSWORD, {"X-Forwarded-Proto": "https"})
    assert not _secure(_cookie(spoofed, direct.settings))


def _app_client(gateway_cluster, tmp_path, client=("testclient", 50000), **overrides):
    from fastapi.testclient import TestClient

    from services.gateway.app import create_app

    settings = gateway_settings(gateway_cluster, f"sqlite:///{tmp_path / 'gateway.db'}", tmp_path, **overrides)
    app = create_app(settings, clock=FakeClock())
    return app, TestClient(app, client=client)


def test_the_cookie_is_secure_over_tls_and_when_forced(gateway_cluster, tmp_path):
    for forced in (False, True):
        app, client = _app_client(gateway_cluster, tmp_path / str(forced), cookie_secure=forced)
        with client:
            username = Served(app, "").user()
            settings = app.state.gateway.settings
            credentials = {"username": username, "password": PASSWORD}
            # TLS to the gateway itself: the ASGI scope's scheme is https (uvicorn with --ssl-*)
            assert _secure(_cookie(client.post("https://testserver/api/v1/auth/login", json=credentials), settings))
            client.cookies.clear()
            plain = _cookie(client.post("http://testserver/api/v1/auth/login", json=credentials), settings)
            assert _secure(plain) == forced


# -- /metrics ------------------------------------------------------------------------------------------------
def test_without_a_token_metrics_answer_only_direct_loopback_requests(direct, gateway_cluster, tmp_path):
    with direct.client(OWNER) as client:
        assert client.get("/metrics").status_code == 200
        assert "vpr_gateway_requests_total" in client.get("/metrics").text
        forwarded = client.get("/metrics", headers={"X-Forwarded-For": "203.0.113.9"})
        assert forwarded.status_code == 403 and "VPR_GATEWAY_METRICS_TOKEN" in forwarded.json()["error"]["message"]
    _, remote = _app_client(gateway_cluster, tmp_path, client=("192.0.2.1", 40000), metrics_token=None)
    with remote:
        assert remote.get("/metrics").status_code == 403


def test_with_a_token_metrics_need_it_from_everywhere(proxied):
    with proxied.client(OWNER) as client:
        for headers in (
            {},
            {"Authorization": "Bearer wrong-token-of-some-length"},
            {"Authorization": METRICS_TOKEN},
            {"Authorization": f"Basic {METRICS_TOKEN}"},
            {"X-API-Key": METRICS_TOKEN},
        ):
            refused = client.get("/metrics", headers=headers)
            assert refused.status_code == 401 and refused.headers["www-authenticate"] == "Bearer", headers
            assert refused.json()["error"]["code"] == "unauthenticated"
        scraped = client.get("/metrics", headers={"Authorization": f"bearer {METRICS_TOKEN}"})
        assert scraped.status_code == 200 and "vpr_gateway_requests_total" in scraped.text


def test_a_short_metrics_token_names_the_variable():
    from services.gateway.config import GatewaySettings
    from services.settings import SettingsError, load_settings

    with pytest.raises(SettingsError) as error:
        load_settings(GatewaySettings, metrics_token="short")
    assert "metrics_token" in str(error.value) and "short'" not in str(error.value)
