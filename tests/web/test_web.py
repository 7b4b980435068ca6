"""The web interface end to end: Debian's Chromium driven by Playwright against a real gateway (uvicorn, in a
thread, on a free port) in front of a real gRPC cluster (embedder, a shard per city, router) serving the demo
gallery, built by `vpr.demo.build_demo` as `make demo` builds it, only tiny. The images dropped in the browser
are the demo's own query photos, so the results page knows and shows their true positions. SQLite.

Skipped, with the reason, only when /usr/bin/chromium, playwright or the vendored assets
(scripts/install-web-assets.sh) are missing. Screenshots go to artifacts/screenshots/.
"""

from __future__ import annotations

import base64
import csv
import io
import json
import math
import os
import re
import shutil
import time
import uuid
from pathlib import Path

import pytest

from tests.support.gateway import CLUSTER_LONG_SIDES, PASSWORD, Cluster, FakeClock, gateway_settings, serve_app

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
ROOT = Path(__file__).resolve().parents[2]
VENDOR = ROOT / "services" / "gateway" / "static" / "vendor"
AXE = VENDOR / "axe-core" / "axe.min.js"
SCREENSHOTS = ROOT / "artifacts" / "screenshots"
DESKTOP = {"width": 1280, "height": 900}
PHONE = {"width": 390, "height": 844}
ADMIN = ("admin", "admin password 123")
DEMO_PANORAMAS, DEMO_QUERIES = 3, 2  # per demo city (7 crops per panorama): tiny, for 2 shared CPU cores


def _requirements() -> str | None:
    if not CHROMIUM.exists():
        return f"{CHROMIUM} is missing (apt-get install chromium)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install playwright; never `playwright install`)"
    from services.gateway.web import missing_vendor_files

    missing = missing_vendor_files()
    if missing or not AXE.exists():
        return f"vendored web assets missing ({', '.join(missing) or AXE.name}): run scripts/install-web-assets.sh"
    return None


MISSING = _requirements()
if MISSING and os.environ.get("VPR_TEST_REQUIRE_BROWSER") == "1":
    raise RuntimeError(f"the browser tests must run here (VPR_TEST_REQUIRE_BROWSER=1), but {MISSING}")
pytestmark = pytest.mark.skipif(MISSING is not None, reason=str(MISSING))


class WebGateway:
    def __init__(self, url: str, clock: FakeClock, app, cluster: Cluster, demo_data: Path):
        self.url, self.clock, self.app, self.cluster, self.demo_data = url, clock, app, cluster, demo_data
        self.gateway = app.state.gateway

    def user(self, role: str = "user") -> tuple[str, str]:
        username = f"{role}-{uuid.uuid4().hex[:8]}"
        with self.gateway.database.session() as db:
            self.gateway.auth.create_user(db, username, PASSWORD, role)
        return username, PASSWORD

    def queries(self, city: str):
        """The demo's query photos of `city` with their true positions (ImageRecords, absolute paths)."""
        from vpr.datasets import read_manifest

        return read_manifest(self.demo_data / city / "queries.csv", city)

    def pois(self, city: str) -> list[dict]:
        with open(self.demo_data / city / "pois.csv", newline="") as handle:
            return list(csv.DictReader(handle))


@pytest.fixture(scope="module")
def demo_cluster(gateway_cluster, tmp_path_factory):
    """The demo gallery behind shards and a router of its own, built as services/launch.py (`make demo`) builds
    it: vpr.demo.build_demo through the cluster's embedder. The session's embedder (the gateway tests' one) does
    the build and the gateway's queries alike, so both share one model and no second model is loaded."""
    from services.router.config import RouterSettings
    from services.shard.config import ShardSettings
    from vpr.api import VPR
    from vpr.cluster.remote import RemoteEmbedder
    from vpr.demo import build_demo, demo_cities

    root, loop = tmp_path_factory.mktemp("demo"), gateway_cluster.loop
    with RemoteEmbedder(gateway_cluster.embedder_addr) as remote:
        api = VPR(root / "store", embedder=remote, progress=False)
        assert build_demo(api, root / "data", panoramas=DEMO_PANORAMAS, queries=DEMO_QUERIES) == list(demo_cities())
        model_id, dim = remote.model_id, remote.descriptor_dim
    cities = api.store.cities()
    # input_long_side as the embedder's: re-ranking shards load the gallery's own model, and extract the
    # gallery's local features before the tests start (as `make demo` has its shards do)
    shards = {
        city: loop.start_shard(
            ShardSettings(
                store_root=api.store.root,
                city=city,
                watch_interval_s=0,
                grace_s=0,
                input_long_side=64,
                long_sides=CLUSTER_LONG_SIDES,
                rerank_prepare=True,
            )
        )
        for city in cities
    }
    for shard, _ in shards.values():
        shard.servicer.wait_local_features(timeout_s=120)
    shards_file = root / "shards.json"
    shards_file.write_text(json.dumps({"shards": [{"city": c, "addresses": [a]} for c, (_, a) in shards.items()]}))

    router, router_addr = loop.start_router(RouterSettings(shards_file=shards_file, grace_s=0, cache_memory_entries=0))
    items = {city: [(item, Path(item["path"])) for item in api.store.open(city).items.iter_items()] for city in cities}
    yield (
        Cluster(loop, gateway_cluster.embedder_addr, router_addr, api.store.root, model_id, dim, items),
        root / "data",
    )
    loop.run(router.stop(0))
    for shard, _ in shards.values():
        loop.run(shard.stop(0))


@pytest.fixture(scope="module")
def web(demo_cluster, tmp_path_factory):
    from services.gateway.app import create_app

    cluster, demo_data = demo_cluster
    clock = FakeClock()
    url = f"sqlite:///{tmp_path_factory.mktemp('web-sqlite') / 'gateway.db'}"
    settings = gateway_settings(
        cluster,
        url,
        tmp_path_factory.mktemp("web-storage"),
        admin_username=ADMIN[0],
        admin_password=ADMIN[1],
        demo_data_dir=demo_data,
        login_rate_limit=1000,
        map_tile_url="",
        redis_url=None,
    )
    app = create_app(settings, clock=clock)
    with serve_app(app, settings) as url:  # as `python -m services.gateway` serves it
        yield WebGateway(url, clock, app, cluster, demo_data)


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        yield chromium
        chromium.close()


@pytest.fixture
def context(browser, web):
    context = browser.new_context(base_url=web.url, viewport=DESKTOP)
    external: list[str] = []

    def guard(route):
        if route.request.url.startswith(web.url):
            route.continue_()
        else:  # nothing may leave the machine: tiles, CDNs, fonts
            external.append(route.request.url)
            route.abort()

    context.route("**/*", guard)
    context.set_default_timeout(20_000)
    violations = watch_csp(context)
    yield context
    context.close()
    assert external == [], f"external requests: {external}"
    assert violations == [], f"Content-Security-Policy violations: {violations}"


def watch_csp(context) -> list[str]:
    """What the gateway's Content-Security-Policy blocked on any page of `context` (Chromium says so on the
    console): the pages must work under the policy as served, so a blocked script or style fails the test."""
    violations: list[str] = []

    def on_console(message):
        if "Content Security Policy" in message.text:
            violations.append(message.text)

    context.on("console", on_console)
    return violations


def login(page, username: str, password: str) -> None:
    page.goto("/login")
    page.get_by_label("Username").fill(username)
    page.get_by_label("Password").fill(password)
    page.get_by_role("button", name="Log in").click()
    page.wait_for_url(lambda url: not url.endswith("/login") and "/login?" not in url)
    page.locator("#whoami").filter(has_text=username).wait_for()


def check_accessibility(page, name: str) -> None:
    # By URL, not inlined: the page's Content-Security-Policy allows its own origin's scripts only.
    page.add_script_tag(url="/static/vendor/axe-core/axe.min.js")
    result = page.evaluate("""async () => {
        const r = await axe.run(document, {resultTypes: ['violations']});
        return r.violations.map(v => ({id: v.id, impact: v.impact, help: v.help,
                                       nodes: v.nodes.slice(0, 3).map(n => n.target.join(' '))}));
    }""")
    bad = [v for v in result if v["impact"] in ("serious", "critical")]
    assert bad == [], f"{name}: {bad}"


def screenshot(page, name: str) -> None:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    for label, size in (("desktop", DESKTOP), ("phone", PHONE)):
        page.set_viewport_size(size)
        page.wait_for_timeout(300)
        page.screenshot(path=str(SCREENSHOTS / f"{name}-{label}.png"), full_page=True)
        if label == "phone":
            check_accessibility(page, f"{name} (phone)")
    page.set_viewport_size(DESKTOP)


def drop_file(page, selector: str, path: Path) -> None:
    """A real drop event carrying a File, as a drag from the desktop delivers it."""
    page.evaluate(
        """([selector, name, data]) => {
        const bytes = Uint8Array.from(atob(data), c => c.charCodeAt(0));
        const transfer = new DataTransfer();
        transfer.items.add(new File([bytes], name, {type: 'image/jpeg'}));
        const target = document.querySelector(selector);
        for (const type of ['dragenter', 'dragover', 'drop'])
            target.dispatchEvent(new DragEvent(type, {dataTransfer: transfer, bubbles: true, cancelable: true}));
    }""",
        [selector, path.name, base64.b64encode(path.read_bytes()).decode()],
    )


# -- tests ---------------------------------------------------------------------------------------------------
def test_pages_are_public_shells_and_login_is_accessible(context, web):
    import httpx

    for path in ("/login", "/", "/search", "/results", "/account", "/admin"):
        response = httpx.get(web.url + path)
        assert response.status_code == 200 and "<main" in response.text, path
    assert httpx.get(web.url + "/api/v1/me").status_code == 401  # the data still needs a session or key
    page = context.new_page()
    page.goto("/search")
    page.wait_for_url("**/login?**")  # no session: the page's script sends the browser to log in
    check_accessibility(page, "login")
    page.get_by_label("Username").fill(ADMIN[0])
    page.get_by_label("Password").fill("wrong password")
    page.get_by_role("button", name="Log in").click()
    # Locator waits, not wait_for_function: Playwright builds that predicate with new Function, which the
    # pages' Content-Security-Policy (no 'unsafe-eval') refuses, as it should.
    page.locator("#password-error").filter(has_text=re.compile(r"\S")).wait_for()
    assert page.get_by_label("Password").get_attribute("aria-invalid") == "true"


def test_search_two_demo_queries_with_a_radius_shows_tables_markers_and_true_positions(context, web):
    from vpr.geo import haversine_m

    username, password = web.user()
    page = context.new_page()
    login(page, username, password)
    check_accessibility(page, "home")
    page.get_by_role("link", name="Search", exact=True).click()
    page.wait_for_url("**/search")
    queries = web.queries("turin")[:2]  # the demo's own query photos: the demo knows where they were taken
    dropped, chosen = (Path(q.path) for q in queries)
    drop_file(page, "#dropzone", dropped)
    page.locator("#files").set_input_files(str(chosen))
    thumbs = page.locator("#selected li")
    assert thumbs.count() == 2
    # remove and add again: the remove button works
    page.get_by_role("button", name=f"Remove {chosen.name}").click()
    assert thumbs.count() == 1
    page.locator("#files").set_input_files(str(chosen))
    assert thumbs.count() == 2
    page.get_by_label("Number of predictions").fill("5")
    # the area: find a POI of the demo gallery, click the map, set the radius with the keyboard
    page.locator("#places option").first.wait_for(state="attached")
    poi = web.pois("turin")[0]
    place = page.get_by_label("Find a city or place")
    place.fill(f"{poi['name']} (turin)")  # the full label: the demo cities share POI names
    place.press("Enter")
    assert abs(float(page.get_by_label("Centre latitude").input_value()) - float(poi["lat"])) < 1e-4
    page.locator("#search-map").scroll_into_view_if_needed()  # the mouse only reaches what is in the viewport
    map_box = page.locator("#search-map").bounding_box()
    page.mouse.click(map_box["x"] + map_box["width"] / 2, map_box["y"] + map_box["height"] / 2)
    page.locator("#search-map .leaflet-interactive").first.wait_for()  # the circle
    slider = page.get_by_label("Radius")
    slider.focus()
    slider.press("Home")
    for _ in range(30):
        slider.press("ArrowRight")  # 30 × 50 m
    assert slider.input_value() == "1500"
    assert page.locator("#radius-out").inner_text() == "1.50 km"
    check_accessibility(page, "search")
    screenshot(page, "search")
    page.get_by_role("button", name="Search", exact=True).click()
    page.locator("#results table.predictions").nth(1).wait_for()
    assert page.locator("#progress-list li.state-done").count() == 2
    tables = page.locator("#results table.predictions")
    assert tables.count() == 2
    for i in range(2):
        rows = tables.nth(i).locator("tbody tr")
        assert rows.count() == 5
        assert set(rows.locator("td:nth-child(3)").all_inner_texts()) == {"turin"}  # the circle keeps milan, rome out
    # each query's true position, from the demo's queries.csv, is shown and the distances are measured from it
    assert page.locator("#results figure.query-image figcaption").all_inner_texts() == [
        f"True position: {q.lat:.5f}, {q.lng:.5f} (turin)" for q in queries
    ]
    assert "Distance to true position" in tables.nth(0).locator("thead").inner_text()
    markers = page.locator("#results .result-map .num-marker:not(.truth)")
    assert markers.count() == 10
    assert page.locator("#results .result-map .num-marker.truth").count() == 2
    assert page.locator("#results .result-map path.leaflet-interactive, #results .result-map canvas").count() >= 2
    with page.expect_download() as download:
        page.get_by_role("button", name="Download CSV").click()
    rows = list(csv.DictReader(io.StringIO(Path(download.value.path()).read_text())))
    assert len(rows) == 10 and list(rows[0])[:4] == ["query", "query_name", "rank", "city"]
    truth = {Path(q.path).name: q for q in queries}
    panoramas = {item["pano_id"] for item, _ in web.cluster.items["turin"]}
    for row in rows:  # predictions of the demo gallery, measured from the query's own true position
        assert row["pano_id"] in panoramas, row
        q = truth[row["query_name"]]
        assert abs(int(row["distance_m"]) - haversine_m(q.lat, q.lng, float(row["lat"]), float(row["lng"]))) <= 1
    assert tables.nth(0).locator("tbody tr td:nth-child(5)").first.inner_text() == f"{rows[0]['distance_m']} m"
    with page.expect_download() as download:
        page.get_by_role("button", name="Download JSON").click()
    assert '"predictions"' in Path(download.value.path()).read_text()
    check_accessibility(page, "results")
    screenshot(page, "results")
    area = page.locator("#results p.search-area").all_inner_texts()
    assert len(area) == 2 and area[0].startswith("Search area: within 1.50 km of ")
    # the results again, by link; and the search appears on the home page
    page.get_by_role("link", name="Link to these results").click()
    page.locator("#results table.predictions").nth(1).wait_for()
    # with the search circle again (drawn on each map and stated under it), from the search's saved parameters
    assert page.locator("#results p.search-area").all_inner_texts() == area
    page.goto("/")
    page.locator("#recent tbody tr").filter(has_text=dropped.name).first.wait_for()


def test_a_re_ranked_search_shows_verified_inliers(context, web):
    username, password = web.user()
    page = context.new_page()
    login(page, username, password)
    page.goto("/search")
    query = Path(web.queries("milan")[0].path)
    page.locator("#files").set_input_files(str(query))
    page.get_by_label("Number of predictions").fill("3")
    page.get_by_label("Re-rank").check()
    page.get_by_role("button", name="Search", exact=True).click()
    table = page.locator("#results table.predictions").first
    table.wait_for()
    assert table.locator("thead th").last.inner_text() == "Verified inliers"
    inliers = [int(text) for text in table.locator("tbody tr td:last-child").all_inner_texts()]
    assert len(inliers) == 3 and inliers[0] > 0
    page.get_by_label("Re-rank").uncheck()  # and off again: no such column
    page.get_by_role("button", name="Search", exact=True).click()
    heads = page.locator("#results table.predictions thead")
    heads.filter(has_not_text="inliers").first.wait_for()
    assert "inliers" not in heads.first.inner_text()


def test_a_voted_search_says_its_views_voted(context, web):
    username, password = web.user()
    page = context.new_page()
    login(page, username, password)
    page.goto("/search")
    page.locator("#files").set_input_files(str(Path(web.queries("turin")[0].path)))
    page.get_by_label("Number of predictions").fill("4")
    page.get_by_label("Ranking").select_option("voting")
    page.get_by_role("button", name="Search", exact=True).click()
    table = page.locator("#results table.predictions").first
    table.wait_for()
    assert table.locator("tbody tr").count() == 4
    # the gateway voted (the note comes from the answer's `views`): a demo query photo is cut into 3 views
    assert "each of this image's 3 views voted" in page.locator("#results .voted").first.inner_text()
    check_accessibility(page, "voted results")
    page.get_by_label("Ranking").select_option("distance")  # and back: no such note
    page.get_by_role("button", name="Search", exact=True).click()
    page.locator("#results .voted").wait_for(state="detached")


def test_dragging_the_radius_handle_sets_the_radius(context, web):
    username, password = web.user()
    page = context.new_page()
    login(page, username, password)
    page.goto("/search")
    page.locator("#places option").first.wait_for(state="attached")
    place = page.get_by_label("Find a city or place")
    place.fill("milan")
    # centres the area on the city at zoom 14 or more, with the default 500 m; from the all-cities view that is a
    # jump of more zoom levels than Leaflet animates, so the markers are in place at once
    place.press("Enter")
    slider = page.get_by_label("Radius")
    assert slider.input_value() == "500"
    page.locator("#search-map").scroll_into_view_if_needed()  # the mouse only reaches what is in the viewport

    def point(locator, anchor_x: float, anchor_y: float) -> tuple[float, float]:
        box = locator.bounding_box()
        return box["x"] + box["width"] * anchor_x, box["y"] + box["height"] * anchor_y

    centre = point(page.locator('#search-map .leaflet-marker-icon[title^="Search centre"]'), 0.5, 1.0)  # pin tip
    handle = point(page.locator("#search-map .radius-handle"), 0.5, 0.5)
    assert handle[0] - centre[0] > 20  # the handle sits on the circle's east edge
    # drag the handle with the mouse to twice its distance from the centre: the radius doubles (to 50 m steps)
    page.mouse.move(*handle)
    page.mouse.down()
    page.mouse.move(2 * handle[0] - centre[0], handle[1], steps=8)
    page.mouse.up()
    radius = int(slider.input_value())
    assert 900 <= radius <= 1100 and radius % 50 == 0, radius
    assert page.locator("#radius-out").inner_text() == f"{radius / 1000:.2f} km"
    # after the drag the handle is redrawn on the new edge, about twice as far out
    moved = point(page.locator("#search-map .radius-handle"), 0.5, 0.5)
    assert (moved[0] - centre[0]) / (handle[0] - centre[0]) == pytest.approx(radius / 500, rel=0.1)


VERTEX = re.compile(r"[ML](-?[\d.]+) (-?[\d.]+)")
LAND_RGB, SEA_RGB = (0xF4, 0xF2, 0xEA), (0xD3, 0xE1, 0xEA)  # maps.js's land fill, web.css's .offline-map


def rings(path) -> list[list[tuple[float, float]]]:
    """The vertices of each ring of a Leaflet SVG path (`M x yL x y…z` per ring), in layer pixels; a layer
    outside the view is `M0 0`."""
    d = path.get_attribute("d") or ""
    return [[(float(x), float(y)) for x, y in VERTEX.findall("M" + part)] for part in d.split("M")[1:]]


def poll(page, check, timeout_s: float = 15.0):
    """Wait for `check()` to be truthy and return it (no wait_for_function: the page's CSP refuses its eval)."""
    deadline = time.monotonic() + timeout_s
    while not (result := check()):
        assert time.monotonic() < deadline, "timed out"
        page.wait_for_timeout(100)
    return result


def mercator(lng: float, lat: float) -> tuple[float, float]:
    """Web Mercator at zoom 0 (a 256-pixel world), as Leaflet projects."""
    y = math.log(math.tan(math.radians(lat)) + 1 / math.cos(math.radians(lat)))
    return (lng + 180) / 360 * 256, (1 - y / math.pi) / 2 * 256


def test_the_map_reads_offline_at_country_zoom_and_outlines_cities_by_their_hull(context, web, tmp_path):
    from collections import Counter

    import numpy as np
    from PIL import Image

    username, password = web.user()
    page = context.new_page()
    requested: list[str] = []
    page.on("request", lambda request: requested.append(request.url))
    login(page, username, password)
    page.goto("/search")
    the_map = page.locator("#search-map")
    land, borders = the_map.locator("path.world-land"), the_map.locator("path.world-borders")
    # the first view fits the demo cities (Turin, Milan, Rome): a country's zoom, far from any gallery point
    poll(page, lambda: land.count() and borders.count() and sum(map(len, rings(land))) > 200)
    assert sum(map(len, rings(borders))) > 20  # Italy's borders with France, Switzerland, Austria, Slovenia
    shot = tmp_path / "map-country-zoom.png"
    the_map.screenshot(path=str(shot))
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(shot, SCREENSHOTS / shot.name)  # for a person to look at
    pixels = np.asarray(Image.open(shot).convert("RGB")).reshape(-1, 3)
    colours = Counter(map(tuple, pixels.tolist()))
    total = len(pixels)
    assert colours[LAND_RGB] / total > 0.15 and colours[SEA_RGB] / total > 0.05, colours.most_common(4)
    assert sum(n for c, n in colours.items() if sum(c) < 600) > 300  # coasts, borders, outlines, labels

    # the whole world: no edge across it (world-atlas keeps Russia, Fiji, Antarctica whole at ±180°)
    zoom_out = the_map.locator(".leaflet-control-zoom-out")
    while "leaflet-disabled" not in (zoom_out.get_attribute("class") or ""):
        zoom_out.click()
        page.wait_for_timeout(300)

    def width() -> float:
        xs = [x for ring in rings(land) for x, _ in ring]
        return max(xs) - min(xs)

    poll(page, lambda: width() < 260)  # zoom 0: 256 pixels from -180° to 180°
    bottom = max(y for ring in rings(land) for _, y in ring)
    for ring in rings(land):
        for (x0, y0), (x1, y1) in zip(ring, ring[1:] + ring[:1]):
            if abs(x1 - x0) > 128:  # only Antarctica's edge along the pole (the bottom of the map) is that long
                assert y0 == y1 == bottom, ((x0, y0), (x1, y1))

    # a city, close: its outline is the convex hull of its items, drawn through the hull's vertices
    place = page.get_by_label("Find a city or place")
    place.fill("turin")
    place.press("Enter")
    for _ in range(4):  # past the place search's zoom 14: the demo's few panoramas lie within some 20 m
        the_map.locator(".leaflet-control-zoom-in").click()
        page.wait_for_timeout(300)
    outlines = the_map.locator("path.city-outline")
    drawn = poll(page, lambda: [r for i in range(outlines.count()) for r in rings(outlines.nth(i)) if len(r) > 1])
    turin = next(c for c in page.request.get("/api/v1/cities").json()["cities"] if c["city"] == "turin")
    assert turin["hull"]["type"] == "Polygon"
    hull = turin["hull"]["coordinates"][0][:-1]
    b = turin["bbox"]
    assert {tuple(v) for v in hull} != {
        (x, y) for x in (b["min_lng"], b["max_lng"]) for y in (b["min_lat"], b["max_lat"])
    }
    [ring] = drawn  # the other cities are far outside the view
    assert len(ring) == len(hull) and math.dist(ring[0], ring[1]) > 10
    projected = [mercator(lng, lat) for lng, lat in hull]
    scale = math.dist(ring[0], ring[1]) / math.dist(projected[0], projected[1])
    assert abs(math.log2(scale) - round(math.log2(scale))) < 0.05  # a zoom level
    scale = 2 ** round(math.log2(scale))
    for (x, y), (px, py) in zip(ring, projected):
        assert abs((x - ring[0][0]) - scale * (px - projected[0][0])) <= 1.5
        assert abs((y - ring[0][1]) - scale * (py - projected[0][1])) <= 1.5

    outside = [url for url in requested if not url.startswith(web.url + "/")]
    assert outside == [] and any(url.endswith("/static/vendor/world-atlas/countries-50m.json") for url in requested)


TILES = "https://tiles.example.test/{z}/{x}/{y}.png"
PNG_1PX = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg=="
)


def test_tiles_stay_opt_in_and_replace_the_offline_base(browser, web, tmp_path):
    """With VPR_GATEWAY_MAP_TILE_URL set, the map asks that server for tiles (answered here: nothing leaves the
    machine), draws no land or borders of its own and never fetches them."""
    from services.gateway.app import create_app

    settings = web.gateway.settings.model_copy(
        update={"database_url": f"sqlite:///{tmp_path / 'tiles.db'}", "map_tile_url": TILES}
    )
    app = create_app(settings, clock=web.clock)
    with serve_app(app, settings) as url:
        context = browser.new_context(base_url=url, viewport=DESKTOP)
        context.set_default_timeout(20_000)
        tiles: list[str] = []

        def serve(route):
            if route.request.url.startswith("https://tiles.example.test/"):
                tiles.append(route.request.url)
                route.fulfill(status=200, content_type="image/png", body=PNG_1PX)
            elif route.request.url.startswith(url + "/"):
                route.continue_()
            else:
                route.abort()

        context.route("**/*", serve)
        violations = watch_csp(context)
        try:
            page = context.new_page()
            requested: list[str] = []
            page.on("request", lambda request: requested.append(request.url))
            login(page, *ADMIN)
            page.goto("/search")
            page.locator("#search-map .leaflet-tile-loaded").first.wait_for()
            page.locator("#search-map path.city-outline").first.wait_for(state="attached")
            assert page.locator("#search-map path.world-land, #search-map path.world-borders").count() == 0
            assert "offline-map" not in (page.locator("#search-map").get_attribute("class") or "")
        finally:
            context.close()
    # Leaflet cancels a tile it no longer wants by pointing it at a data: GIF of its own (a constant inside
    # leaflet.js), which img-src refuses: harmless (the cancel happens either way), and not worth `data:` in CSP
    blank_tile = "data:image/gif;base64,R0lGODlhAQABAAD/ACwAAAAAAQABAAACADs="
    assert tiles and [v for v in violations if blank_tile not in v] == []
    assert not any("world-atlas" in u for u in requested)
    assert all(u.startswith((url + "/", "https://tiles.example.test/")) for u in requested)


def test_an_admin_creates_a_user_who_then_logs_in(context, web):
    import httpx

    page = context.new_page()
    login(page, *ADMIN)
    page.get_by_role("link", name="Admin").click()
    page.wait_for_url("**/admin")
    page.locator("#users tbody tr").first.wait_for()
    form = page.locator("#user-form")
    name = f"new-{uuid.uuid4().hex[:6]}"
    form.get_by_label("Username").fill(name)
    form.get_by_label("Password").fill("short")
    form.get_by_role("button", name="Create user").click()
    page.locator("#np-error").filter(has_text="password").wait_for()  # the API's error, next to its field
    form.get_by_label("Password").fill("a long enough password")
    form.get_by_role("button", name="Create user").click()
    page.locator(f'#users tr[data-user="{name}"]').wait_for()
    page.get_by_role("button", name=f"Details of {name}").click()
    page.locator("#detail-title").filter(has_text=name).wait_for()
    # a key for that user, shown once, that works for them
    page.get_by_label("Key name").fill("ops")
    page.get_by_role("button", name="Create key for this user").click()
    key = page.get_by_label("API key", exact=True).input_value()
    assert httpx.get(web.url + "/api/v1/me", headers={"X-API-Key": key}).json()["username"] == name
    page.locator("#user-keys tbody tr").filter(has_text="ops").wait_for()
    check_accessibility(page, "admin")
    screenshot(page, "admin")
    page.get_by_role("button", name="Log out").click()
    page.wait_for_url("**/login?**")
    login(page, name, "a long enough password")
    assert page.locator(".admin-only").is_hidden()
    # disabled by the admin: the next page load sends them to log in
    other = context.browser.new_context(base_url=web.url)
    admin_page = other.new_page()
    login(admin_page, *ADMIN)
    admin_page.goto("/admin")
    admin_page.get_by_role("button", name=f"Disable {name}").click()
    admin_page.get_by_role("button", name=f"Enable {name}").wait_for()
    other.close()
    page.goto("/account")
    page.wait_for_url("**/login?**")


def test_a_revoked_key_stops_working(context, web):
    import httpx

    username, password = web.user()
    page = context.new_page()
    login(page, username, password)
    page.goto("/account")
    page.get_by_label("Key name").fill("laptop")
    page.get_by_role("button", name="Create key").click()
    key = page.get_by_label("API key", exact=True).input_value()
    assert key.startswith("vpr_")
    assert httpx.get(web.url + "/api/v1/me", headers={"X-API-Key": key}).json()["username"] == username
    check_accessibility(page, "account")
    row = page.locator("#my-keys tbody tr").filter(has_text="laptop")
    row.get_by_role("button", name="Revoke").click()
    row.filter(has_text="revoked").wait_for()
    assert httpx.get(web.url + "/api/v1/me", headers={"X-API-Key": key}).status_code == 401
    page.reload()
    assert page.get_by_label("API key", exact=True).count() == 0  # shown once: never again


def test_an_idle_session_is_warned_then_logged_out(browser, web):
    import httpx

    username, password = web.user()
    context = browser.new_context(base_url=web.url, viewport=DESKTOP)
    violations = watch_csp(context)
    try:
        context.clock.install()
        page = context.new_page()
        login(page, username, password)
        cookie = {c["name"]: c["value"] for c in context.cookies()}
        assert httpx.get(web.url + "/api/v1/me", cookies=cookie).status_code == 200
        warning = page.locator("#idle-warning")
        assert warning.is_hidden()
        context.clock.run_for("04:35")  # browser time: 4 min 35 s without activity
        warning.wait_for(state="visible")
        assert "logged out" in warning.inner_text()
        web.clock.advance(301)  # server time: the session is past its 5 idle minutes
        assert httpx.get(web.url + "/api/v1/me", cookies=cookie).status_code == 401
        context.clock.run_for(30)
        page.wait_for_url("**/login?reason=idle**")
        assert "inactivity" in page.locator("#login-notice").inner_text()
    finally:
        context.close()
    assert violations == [], f"Content-Security-Policy violations: {violations}"
