"""The web interface: server-rendered pages (Jinja2 templates) with small vanilla scripts, served by the gateway.

The pages are public shells (WEB_PAGES): they carry no data. Their scripts read everything from the API with
the session cookie, and a 401 sends the browser back to /login. Leaflet, topojson-client and world-atlas (the
offline map's land and borders) are vendored from the npm registry by scripts/install-web-assets.sh into
static/vendor/ (not committed); without them every page answers 503 saying so, and the gateway logs an error
at start. The API keeps working either way.

`GET /api/v1/demo/queries?name=` gives the true position of a demo query (by file name), read from
`<demo_data_dir>/<city>/queries.csv`; 404 when the name is not a demo query or no demo data is configured.
"""

from __future__ import annotations

import csv
import json
import logging
from functools import lru_cache
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from jinja2 import Environment, FileSystemLoader, select_autoescape

from services.gateway.config import GatewaySettings
from services.gateway.deps import GatewayDep, current_principal
from services.gateway.errors import ApiError

log = logging.getLogger(__name__)

HERE = Path(__file__).resolve().parent
STATIC_DIR = HERE / "static"
TEMPLATES_DIR = HERE / "templates"
VENDOR_DIR = STATIC_DIR / "vendor"
# the map's offline base (land, borders) is part of the interface: without it a map far from a city is blank
REQUIRED_VENDOR_FILES = (
    "leaflet/leaflet.js",
    "leaflet/leaflet.css",
    "topojson-client/topojson-client.min.js",
    "world-atlas/countries-50m.json",
)
INSTALL_HINT = (
    "run scripts/install-web-assets.sh (npm: leaflet@1.9.4, axe-core@4.10.2, topojson-client@3.1.0, world-atlas@2.0.2)"
)
# path -> (template, title, needs the admin role); every one is reachable without credentials.
WEB_PAGES = {
    "/login": ("login.html", "Log in", False),
    "/": ("home.html", "Home", False),
    "/search": ("search.html", "Search", False),
    "/results": ("results.html", "Results", False),
    "/account": ("account.html", "Account", False),
    "/admin": ("admin.html", "Administration", True),
}


def missing_vendor_files(vendor: Path = VENDOR_DIR) -> list[str]:
    return [name for name in REQUIRED_VENDOR_FILES if not (vendor / name).is_file()]


def _environment() -> Environment:
    return Environment(
        loader=FileSystemLoader(TEMPLATES_DIR),
        autoescape=select_autoescape(["html"]),
        trim_blocks=True,
        lstrip_blocks=True,
    )


def install_web(app: FastAPI, settings: GatewaySettings) -> None:
    """Mount /static and the pages on `app`, plus the demo-query lookup (authenticated)."""
    missing = missing_vendor_files()
    if missing:
        log.error("web interface disabled: vendored assets missing (%s); %s", ", ".join(missing), INSTALL_HINT)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    templates = _environment()
    page_config = {
        "tileUrl": settings.map_tile_url,
        "tileAttribution": settings.map_tile_attribution,
        "idleTimeoutS": settings.session_idle_s,
        "warnBeforeS": min(30.0, settings.session_idle_s / 2),
        "maxFiles": settings.max_files_per_request,
        "maxK": settings.max_k,
        "defaultK": settings.default_k,
        "maxSave": settings.max_saved_predictions,
    }
    pages = APIRouter(include_in_schema=False)

    def render(path: str):
        template, title, admin = WEB_PAGES[path]

        async def page(request: Request):
            if missing_vendor_files():
                return HTMLResponse(
                    "<!doctype html><html lang=en><title>Web interface unavailable</title><main><h1>Web interface "
                    f"unavailable</h1><p>The vendored assets are missing: {', '.join(missing_vendor_files())}. "
                    f"An operator must {INSTALL_HINT}.</p></main></html>",
                    status_code=503,
                )
            html = templates.get_template(template).render(
                title=title, path=path, admin_page=admin, config_json=json.dumps(page_config)
            )
            return HTMLResponse(html, headers={"Cache-Control": "no-store"})

        return page

    for path in WEB_PAGES:
        pages.add_api_route(path, render(path), methods=["GET"], response_class=HTMLResponse)

    @pages.get("/index.html")
    async def index():
        return RedirectResponse("/", status_code=307)

    app.include_router(pages)
    app.include_router(demo_router)


demo_router = APIRouter(prefix="/api/v1/demo", dependencies=[Depends(current_principal)], tags=["demo"])


@lru_cache(maxsize=8)
def _demo_queries(root: str, mtime_key: tuple) -> dict[str, dict]:
    found: dict[str, dict] = {}
    for manifest in sorted(Path(root).glob("*/queries.csv")):
        city = manifest.parent.name
        with open(manifest, newline="") as handle:
            for row in csv.DictReader(handle):
                try:
                    lat, lng = float(row["lat"]), float(row["lng"])
                except (KeyError, TypeError, ValueError):
                    continue
                name = Path(row.get("path") or "").name
                if name:
                    found.setdefault(
                        name,
                        {
                            "name": name,
                            "city": row.get("city") or city,
                            "lat": lat,
                            "lng": lng,
                            "heading": row.get("heading"),
                            "night": row.get("night"),
                        },
                    )
    return found


def demo_queries(root: Path) -> dict[str, dict]:
    manifests = sorted(root.glob("*/queries.csv"))
    return _demo_queries(str(root), tuple((str(m), m.stat().st_mtime_ns) for m in manifests))


@demo_router.get("/queries", summary="The true position of a demo query, by file name (404 when not a demo query)")
def demo_query(gateway: GatewayDep, name: Annotated[str, Query(min_length=1, max_length=255)]):
    root = gateway.settings.demo_data_dir
    if root is None or not Path(root).is_dir():
        raise ApiError(404, "no demo data on this gateway (VPR_GATEWAY_DEMO_DATA_DIR)", field="name")
    entry = demo_queries(Path(root)).get(Path(name).name)
    if entry is None:
        raise ApiError(404, f"{name!r} is not a demo query", field="name")
    return entry
