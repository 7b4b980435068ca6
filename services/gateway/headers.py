"""The security headers every response carries (GatewayMiddleware adds them; no handler sets its own).

The web pages load only their own scripts and styles (templates/ holds no inline script, style or event
handler; the page configuration is a non-executable JSON block), so the Content-Security-Policy is
`default-src 'self'`. Images also come from `blob:` (the search page previews dropped photos through object
URLs) and, when VPR_GATEWAY_MAP_TILE_URL is set, from the tile server. No site may frame the pages
(frame-ancestors, and X-Frame-Options for older browsers), no response is sniffed into another type, and no
Referer leaves with a link (a results URL names a job).

FastAPI's /docs and /redoc load Swagger UI and ReDoc from a CDN with inline scripts, so they get the other
headers but no CSP.
"""

from __future__ import annotations

import re

DOCS_PATHS = ("/docs", "/redoc")
_ORIGIN = re.compile(r"^(https?://[^/?#]+)")


def tile_origin(map_tile_url: str) -> str | None:
    """The CSP source of a Leaflet tile URL template: its origin, `{s}` subdomains as a wildcard."""
    match = _ORIGIN.match(map_tile_url.strip())
    if not match:
        return None
    origin = match.group(1).replace("{s}", "*")
    return origin if "{" not in origin else origin.split("://")[0] + ":"  # another placeholder: the scheme only


def content_security_policy(map_tile_url: str = "") -> str:
    images = ["'self'", "blob:"]
    tiles = tile_origin(map_tile_url)
    if tiles:
        images.append(tiles)
    return "; ".join(
        [
            "default-src 'self'",
            f"img-src {' '.join(images)}",
            "object-src 'none'",
            "base-uri 'none'",
            "form-action 'self'",
            "frame-ancestors 'none'",
        ]
    )


class SecurityHeaders:
    def __init__(self, map_tile_url: str = ""):
        common = [
            (b"x-content-type-options", b"nosniff"),
            (b"x-frame-options", b"DENY"),
            (b"referrer-policy", b"no-referrer"),
        ]
        self.docs = common
        self.pages = [*common, (b"content-security-policy", content_security_policy(map_tile_url).encode())]

    def for_path(self, path: str) -> list[tuple[bytes, bytes]]:
        docs = any(path == p or path.startswith(p + "/") for p in DOCS_PATHS)
        return self.docs if docs else self.pages
