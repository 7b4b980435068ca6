"""The containers, for real: deploy/build-images.sh builds the images with no registry (a debootstrap base,
pip-downloaded wheels, Debian's Redis and Prometheus), and deploy/docker-compose.yml, on the host's network
(deploy/docker-compose.host.yml), runs the whole stack on a tiny demo gallery that its own gallery-build
container makes. The README's thesis curl command and a v1 search then go through the containerised
gateway, and their predictions must be panoramas of that gallery.

Needs root, dockerd and Docker Compose v2 (scripts/install-docker.sh, which the test command runs, installs
and starts them); elsewhere the module is skipped, unless VPR_TEST_REQUIRE_DOCKER=1 (the test command) makes
that an error.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
from pathlib import Path
from typing import NamedTuple

import httpx
import pytest

from tests.support.cluster import wait_until

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ["docker", "compose", "-p", "vpr-compose-test"]
COMPOSE += ["-f", str(ROOT / "deploy" / "docker-compose.yml"), "-f", str(ROOT / "deploy" / "docker-compose.host.yml")]
GATEWAY = "http://127.0.0.1:26080"  # deploy/docker-compose.host.yml's ports
PROMETHEUS = "http://127.0.0.1:26090"
PASSWORD = "compose-admin-password"
PANORAMAS = 6  # per city; milan's 6 fall into both of its 2 partitions (CRC-32 of the panorama ids)


def _missing() -> str | None:
    if shutil.which("docker") is None:
        return "no docker client"
    if os.geteuid() != 0:
        return "debootstrap needs root"
    if subprocess.run(["docker", "info"], capture_output=True).returncode != 0:
        return "no dockerd answers"
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode != 0:
        return "no Docker Compose v2"
    return None


MISSING = _missing()
if MISSING and os.environ.get("VPR_TEST_REQUIRE_DOCKER") == "1":
    raise RuntimeError(f"the compose test must run here (VPR_TEST_REQUIRE_DOCKER=1), but {MISSING}")
pytestmark = pytest.mark.skipif(MISSING is not None, reason=str(MISSING))


def _compose(env: dict, *args: str, timeout_s: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([*COMPOSE, *args], env=env, capture_output=True, text=True, timeout=timeout_s)


class Stack(NamedTuple):
    gallery: Path  # the host folder the containers build the gallery in
    user_id: int  # the gateway's admin
    key: str  # an API key of the admin's
    base: str  # the base image every image is built on


def _exit_code(env: dict, service: str) -> int | None:
    """The service's container's exit code, or None while it runs."""
    listed = _compose(env, "ps", "--all", "--format", "json", service).stdout
    rows = [json.loads(line) for line in listed.splitlines() if line.strip()]
    if not rows or rows[0]["State"] != "exited":
        return None
    return int(rows[0]["ExitCode"])


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """The stack up on a gallery built inside it."""
    built = subprocess.run(["sh", str(ROOT / "deploy" / "build-images.sh")], capture_output=True, text=True)
    assert built.returncode == 0, built.stderr[-4000:]
    [base] = re.findall(r"^build-images: built .* on (vpr-base:\w+)$", built.stderr, re.M)
    gallery = tmp_path_factory.mktemp("compose-gallery")
    gallery.chmod(0o777)  # the containers run as uid 10001
    env = {
        **os.environ,
        "VPR_GALLERY_DIR": str(gallery),
        "VPR_ADMIN_PASSWORD": PASSWORD,
        "VPR_METRICS_TOKEN": "compose-test-metrics-token",
        "VPR_DEMO_PANORAMAS": str(PANORAMAS),
        "VPR_DEMO_QUERIES": "2",
    }
    _compose(env, "down", "--volumes", "--remove-orphans")  # what an interrupted run left
    try:
        up = _compose(env, "up", "--detach", "--no-build", "--pull", "never")
        assert up.returncode == 0, up.stderr[-4000:]
        wait_until(lambda: _exit_code(env, "gallery-build") is not None, 600, 2, "gallery-build to finish")
        assert _exit_code(env, "gallery-build") == 0, _compose(env, "logs", "gallery-build").stdout[-4000:]
        wait_until(lambda: _gateway_up(), 120, 1, "the gateway to answer")
        user_id, key = _login()
        wait_until(lambda: _all_cities_served(key), 120, 1, "a healthy shard for every city and partition")
        yield Stack(gallery, user_id, key, base)
    except BaseException:
        print(_compose(env, "logs", "--tail", "40").stdout[-20000:])
        raise
    finally:
        _compose(env, "down", "--volumes", "--remove-orphans")


def _login() -> tuple[int, str]:
    with httpx.Client(base_url=GATEWAY, timeout=30) as client:
        client.post("/api/v1/auth/login", json={"username": "admin", "password": PASSWORD}).raise_for_status()
        user_id = client.get("/api/v1/me").raise_for_status().json()["id"]
        return user_id, client.post("/api/v1/me/keys", json={"name": "compose"}).raise_for_status().json()["key"]


def _gateway_up() -> bool:
    try:
        return httpx.get(f"{GATEWAY}/healthz", timeout=5).status_code == 200
    except httpx.HTTPError:
        return False


def _all_cities_served(key: str) -> bool:
    """Every city has a healthy shard for each of its partitions, all at one version: the gallery build
    publishes milan whole before it splits it, and a shard that has not loaded the split still says whole."""
    cities = httpx.get(f"{GATEWAY}/api/v1/cities", params={"pois": "false"}, headers={"X-API-Key": key}, timeout=10)
    if cities.status_code != 200:
        return False
    served = {}
    for city in cities.json()["cities"]:
        shards = [s for s in city["shards"] if s["healthy"]]
        served[city["city"]] = (
            sorted((s["partition"], s["partitions"]) for s in shards),
            len({s["gallery_version"] for s in shards}),
        )
    return served == {"turin": ([(0, 1)], 1), "milan": ([(0, 2), (1, 2)], 1), "rome": ([(0, 1)], 1)}


def _panoramas(gallery: Path, city: str) -> dict[str, tuple[float, float]]:
    with open(gallery / ".demo-data" / city / "panoramas.csv") as file:
        return {row["pano_id"]: (float(row["lat"]), float(row["lng"])) for row in csv.DictReader(file)}


def _readme_command(marker: str) -> str:
    [line] = [
        line for line in (ROOT / "README.md").read_text().splitlines() if line.startswith("curl") and marker in line
    ]
    return line


def test_the_readme_thesis_curl_answers_from_the_containerised_gallery(stack):
    gallery, user_id, key = stack.gallery, stack.user_id, stack.key
    # The README's command as it stands, with the host-network gateway and the gallery's own demo data.
    command = _readme_command("uploadAndProcessSet?center_lat=")
    command = command.replace("http://127.0.0.1:8080", GATEWAY).replace("var/demo-data/", f"{gallery}/.demo-data/")
    result = subprocess.run(
        ["bash", "-c", command + " --silent --show-error --write-out '\\n%{http_code}'"],
        env={**os.environ, "USER_ID": str(user_id), "KEY": key},
        capture_output=True,
        text=True,
        timeout=120,
    )
    body, status = result.stdout.rsplit("\n", 1)
    assert status == "200", body + result.stderr
    [entry] = json.loads(body)
    predictions = entry["predictions"]
    # num_predictions=10 over 3 cities of PANORAMAS × 7 crops: ten crops, each a panorama the containers built
    assert len(predictions) == 10
    panoramas = {city: _panoramas(gallery, city) for city in ("turin", "milan", "rome")}
    for p in predictions:
        assert p["pano_id"] in panoramas[p["city"]], p
        lat, lng = panoramas[p["city"]][p["pano_id"]]
        assert abs(float(p["lat"]) - lat) < 1e-4 and abs(float(p["lng"]) - lng) < 1e-4, p


def test_a_v1_search_reaches_both_partitions_of_the_split_city(stack):
    gallery, key = stack.gallery, stack.key
    query = gallery / ".demo-data" / "milan" / "queries" / "milan_q0000.jpg"
    with httpx.Client(base_url=GATEWAY, timeout=120) as client:
        response = client.post(
            "/api/v1/search",
            headers={"X-API-Key": key},
            files={"files": (query.name, query.read_bytes(), "image/jpeg")},
            data={"num_preds_per_query": str(PANORAMAS * 7), "cities": "milan"},
        )
    assert response.status_code == 200, response.text
    [entry] = response.json()["results"]
    assert entry["coverage"]["asked"] == ["milan"] and not entry["coverage"]["failed"], entry["coverage"]
    milan = _panoramas(gallery, "milan")
    # every crop of the city comes back: both partitions' shards answered, and nothing else did
    found = {(p["pano_id"], p["cropped_index"]) for p in entry["predictions"]}
    assert {pano for pano, _ in found} == set(milan)
    assert len(found) == PANORAMAS * 7


def test_prometheus_in_its_container_scrapes_every_tier(stack):
    def targets_up() -> bool:
        targets = httpx.get(f"{PROMETHEUS}/api/v1/targets", timeout=10).json()["data"]["activeTargets"]
        return len(targets) == 7 and all(t["health"] == "up" for t in targets)

    wait_until(targets_up, 60, 1, "Prometheus to scrape all 7 targets")


def test_a_second_build_reuses_the_cached_base_and_wheels(stack):
    """After the stack's build: nothing is made again, only Docker's layer cache is read."""
    again = subprocess.run(["sh", str(ROOT / "deploy" / "build-images.sh")], capture_output=True, text=True)
    assert again.returncode == 0, again.stderr[-4000:]
    said = [line for line in again.stderr.splitlines() if line.startswith("build-images:")]
    assert not [line for line in said if re.search(r"debootstrap|docker import|pip download", line)], said
    assert said[-1].startswith("build-images: built vpr:0.1.0"), said


def test_the_images_are_built_from_debian_packages_on_one_base(stack):
    def inspect(image: str, template: str) -> str:
        return subprocess.run(
            ["docker", "image", "inspect", "--format", template, image], capture_output=True, text=True, check=True
        ).stdout.strip()

    [imported] = json.loads(inspect(stack.base, "{{json .RootFS.Layers}}"))  # debootstrap's tree, one layer
    for image in ("vpr:0.1.0", "vpr-redis:0.1.0", "vpr-prometheus:0.1.0"):
        assert json.loads(inspect(image, "{{json .RootFS.Layers}}"))[0] == imported, image
        history = subprocess.run(
            ["docker", "history", "--no-trunc", "--format", "{{.CreatedBy}}", image], capture_output=True, text=True
        ).stdout
        assert "apt-get install" in history, image
    version = subprocess.run(
        [
            "docker",
            "run",
            "--rm",
            "--network",
            "none",
            "vpr:0.1.0",
            "python",
            "-c",
            "import torch; print(torch.__version__)",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert version.stdout.strip() == "2.13.0+cpu", version.stderr[-2000:]
