"""Security headers (issue #13): every response carries a strict Content-Security-Policy (self only), no
framing, no sniffing and no Referer; the templates hold nothing inline that such a policy would block (the
browser tests in tests/web also fail on any CSP violation the real pages cause). Runs on every database."""

from __future__ import annotations

from html.parser import HTMLParser

import pytest

from services.gateway.headers import content_security_policy, tile_origin
from services.gateway.web import WEB_PAGES

EXPECTED = {
    "x-content-type-options": "nosniff",
    "x-frame-options": "DENY",
    "referrer-policy": "no-referrer",
}


def policy(response) -> dict[str, list[str]]:
    directives = [d.split() for d in response.headers["content-security-policy"].split(";") if d.strip()]
    return {d[0]: d[1:] for d in directives}


def test_pages_api_static_and_errors_carry_the_security_headers(gw):
    user = gw.user()
    responses = [gw.client.get(path) for path in WEB_PAGES]  # 200, or 503 without the vendored assets
    responses += [
        gw.client.get("/static/common.js"),
        gw.client.get("/api/v1/me", headers=user.headers),
        gw.client.get("/api/v1/me"),  # 401
        gw.client.get("/no/such/page"),  # 404
        gw.client.post("/api/v1/auth/login", json={"username": "nobody-here", "password": "x" * 12}),
    ]
    for response in responses:
        where = (response.request.method, response.request.url.path, response.status_code)
        for name, value in EXPECTED.items():
            assert response.headers.get(name) == value, (where, name)
        csp = policy(response)
        assert csp["default-src"] == ["'self'"] and csp["frame-ancestors"] == ["'none'"], where
        assert csp["object-src"] == ["'none'"] and csp["base-uri"] == ["'none'"], where
        assert not [source for sources in csp.values() for source in sources if "unsafe" in source], where


def test_the_api_docs_keep_the_headers_but_not_the_policy_they_cannot_meet(gw):
    docs = gw.client.get("/docs")
    assert docs.status_code == 200 and docs.headers["x-frame-options"] == "DENY"
    assert "content-security-policy" not in docs.headers  # Swagger UI: a CDN and an inline script


def test_a_tile_server_is_the_only_other_image_source():
    assert tile_origin("https://{s}.tile.openstreetmap.org/{z}/{x}/{y}.png") == "https://*.tile.openstreetmap.org"
    assert tile_origin("https://tiles.example.org:8443/{z}/{x}/{y}.png") == "https://tiles.example.org:8443"
    assert tile_origin("https://{tenant}.example.org/{z}/{x}/{y}.png") == "https:"
    assert tile_origin("") is None
    assert "img-src 'self' blob: https://tile.example.org;" in content_security_policy(
        "https://tile.example.org/{z}/{x}/{y}.png"
    )
    assert "img-src 'self' blob:;" in content_security_policy("")


class _InlineFinder(HTMLParser):
    """Collects what `default-src 'self'` would block: inline scripts, <style>, style and on* attributes."""

    def __init__(self):
        super().__init__()
        self.found: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag, attrs):
        attributes = dict(attrs)
        if tag == "style":
            self.found.append("<style>")
        if tag == "script":
            executable = attributes.get("type", "text/javascript") in ("text/javascript", "module", "")
            if executable and not attributes.get("src"):
                self._in_script = True
        for name, value in attrs:
            if name == "style" or name.startswith("on"):
                self.found.append(f"<{tag} {name}={value!r}>")
            if name in ("href", "src", "action") and (value or "").lower().startswith("javascript:"):
                self.found.append(f"<{tag} {name}={value!r}>")

    def handle_data(self, data):
        if self._in_script and data.strip():
            self.found.append(f"inline script {data.strip()[:40]!r}")

    def handle_endtag(self, tag):
        if tag == "script":
            self._in_script = False


@pytest.mark.parametrize("path", sorted(WEB_PAGES))
def test_the_pages_hold_nothing_inline_that_the_policy_blocks(path):
    import json

    from services.gateway.web import _environment

    template, title, admin = WEB_PAGES[path]
    html = (
        _environment()
        .get_template(template)
        .render(title=title, path=path, admin_page=admin, config_json=json.dumps({"tileUrl": ""}))
    )
    finder = _InlineFinder()
    finder.feed(html)
    assert finder.found == [], path
