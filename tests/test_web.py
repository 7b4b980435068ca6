"""The web interface end to end: Debian's Chromium driven by Playwright against a real gateway (uvicorn, in a
thread, on a free port) in front of the real test cluster (tests/gateway_fixtures.py), on SQLite.

Skipped, with the reason, only when /usr/bin/chromium, playwright or the vendored assets
(scripts/install-web-assets.sh) are missing. Screenshots go to artifacts/screenshots/.
"""

from __future__ import annotations

import base64
import csv
import os
import socket
import threading
import time
import uuid
from pathlib import Path

import pytest

from gateway_fixtures import CITY_CENTRES, PASSWORD, FakeClock, gateway_settings

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
ROOT = Path(__file__).resolve().parents[1]
VENDOR = ROOT / "services" / "gateway" / "static" / "vendor"
AXE = VENDOR / "axe-core" / "axe.min.js"
SCREENSHOTS = ROOT / "artifacts" / "screenshots"
DESKTOP = {"width": 1280, "height": 900}
PHONE = {"width": 390, "height": 844}
ADMIN = ("admin", "admin password 123")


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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class WebGateway:
    def __init__(self, url: str, clock: FakeClock, app, cluster):
        self.url, self.clock, self.app, self.cluster = url, clock, app, cluster
        self.gateway = app.state.gateway

    def user(self, role: str = "user") -> tuple[str, str]:
        username = f"{role}-{uuid.uuid4().hex[:8]}"
        with self.gateway.database.session() as db:
            self.gateway.auth.create_user(db, username, PASSWORD, role)
        return username, PASSWORD


@pytest.fixture(scope="module")
def web(gateway_cluster, tmp_path_factory):
    import uvicorn

    from services.gateway.app import create_app

    # Demo data: the gallery's own turin images stand in for demo queries, so their true positions are known.
    demo = tmp_path_factory.mktemp("demo-data")
    (demo / "turin").mkdir()
    with open(demo / "turin" / "queries.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["path", "lat", "lng", "city"])
        for item, path in gateway_cluster.items["turin"]:
            writer.writerow([f"queries/{path.name}", item["lat"], item["lng"], "turin"])
    clock = FakeClock()
    url = f"sqlite:///{tmp_path_factory.mktemp('web-sqlite') / 'gateway.db'}"
    settings = gateway_settings(gateway_cluster, url, tmp_path_factory.mktemp("web-storage"),
                                admin_username=ADMIN[0], admin_password=ADMIN[1], demo_data_dir=demo,
                                login_rate_limit=1000, map_tile_url="", redis_url=None)
    app = create_app(settings, clock=clock)
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           access_log=False, log_config=None))
    thread = threading.Thread(target=server.run, name="web-gateway", daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "the gateway did not start"
        time.sleep(0.05)
    yield WebGateway(f"http://127.0.0.1:{port}", clock, app, gateway_cluster)
    server.should_exit = True
    thread.join(30)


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
    yield context
    context.close()
    assert external == [], f"external requests: {external}"


def login(page, username: str, password: str) -> None:
    page.goto("/login")
    page.get_by_label("Username").fill(username)
    page.get_by_label("Password").fill(password)
    page.get_by_role("button", name="Log in").click()
    page.wait_for_url(lambda url: not url.endswith("/login") and "/login?" not in url)
    page.locator("#whoami").filter(has_text=username).wait_for()


def check_accessibility(page, name: str) -> None:
    page.add_script_tag(path=str(AXE))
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
    page.evaluate("""([selector, name, data]) => {
        const bytes = Uint8Array.from(atob(data), c => c.charCodeAt(0));
        const transfer = new DataTransfer();
        transfer.items.add(new File([bytes], name, {type: 'image/jpeg'}));
        const target = document.querySelector(selector);
        for (const type of ['dragenter', 'dragover', 'drop'])
            target.dispatchEvent(new DragEvent(type, {dataTransfer: transfer, bubbles: true, cancelable: true}));
    }""", [selector, path.name, base64.b64encode(path.read_bytes()).decode()])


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
    page.wait_for_function("document.querySelector('#password-error').textContent.trim() !== ''")
    assert page.get_by_label("Password").get_attribute("aria-invalid") == "true"


def test_search_two_images_with_a_radius_shows_tables_and_markers(context, web):
    username, password = web.user()
    page = context.new_page()
    login(page, username, password)
    check_accessibility(page, "home")
    page.get_by_role("link", name="Search", exact=True).click()
    page.wait_for_url("**/search")
    turin = web.cluster.items["turin"][3][1]
    other = web.cluster.items["turin"][5][1]
    drop_file(page, "#dropzone", turin)
    page.locator("#files").set_input_files(str(other))
    thumbs = page.locator("#selected li")
    assert thumbs.count() == 2
    # remove and add again: the remove button works
    page.get_by_role("button", name=f"Remove {other.name}").click()
    assert thumbs.count() == 1
    page.locator("#files").set_input_files(str(other))
    assert thumbs.count() == 2
    page.get_by_label("Number of predictions").fill("5")
    # the area: find a POI of the gallery, click the map, set the radius with the keyboard
    page.locator("#places option").first.wait_for(state="attached")
    place = page.get_by_label("Find a city or place")
    place.fill("Turin Centrale")
    place.press("Enter")
    lat0, lng0 = CITY_CENTRES["turin"]
    assert abs(float(page.get_by_label("Centre latitude").input_value()) - lat0) < 1e-4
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
        assert set(rows.locator("td:nth-child(3)").all_inner_texts()) == {"turin"}
    # the top-1 of a gallery image is itself: its distance to the true position (a demo query here) is 0
    first = tables.nth(0).locator("tbody tr").first
    assert first.locator("td:nth-child(5)").inner_text() == "0 m"
    markers = page.locator("#results .result-map .num-marker:not(.truth)")
    assert markers.count() == 10
    assert page.locator("#results .result-map .num-marker.truth").count() == 2
    assert page.locator("#results .result-map path.leaflet-interactive, #results .result-map canvas").count() >= 2
    with page.expect_download() as download:
        page.get_by_role("button", name="Download CSV").click()
    lines = Path(download.value.path()).read_text().splitlines()
    assert lines[0].startswith("query,query_name,rank,city") and len(lines) == 11
    with page.expect_download() as download:
        page.get_by_role("button", name="Download JSON").click()
    assert '"predictions"' in Path(download.value.path()).read_text()
    check_accessibility(page, "results")
    screenshot(page, "results")
    # the results again, by link; and the search appears on the home page
    page.get_by_role("link", name="Link to these results").click()
    page.locator("#results table.predictions").nth(1).wait_for()
    page.goto("/")
    page.locator("#recent tbody tr").filter(has_text=turin.name).first.wait_for()


def test_an_admin_creates_a_user_who_then_logs_in(context, web):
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
