"""Load and faults through the gateway, on a cluster of real processes the test starts.

Two embedders, two replicas of the turin shard and one of milan, two routers sharing a private Redis
cache, one gateway balancing over the embedders and the routers (its rate limits in the same private
Redis): every tier a `python -m services.<tier>` process on loopback, so a fault is a real signal to a
real process. Clients send gallery images as queries with an API key whose rate limit is raised.

A fault-free pass first records each query's answer. An answer under load or faults is wrong when it
states full coverage and differs from that; one with partial coverage must say so. The report lines
(p50/p99/throughput, and per fault: sent, failed, partial, seconds to full recovery) go in the suite's
summary table (tests/support/report.py).

VPR_TEST_LOAD_CLIENTS and VPR_TEST_LOAD_REQUESTS size the load (defaults fit CI); VPR_TEST_LONG=1 runs
the long version (more clients, a longer soak).
"""

from __future__ import annotations

import io
import os
import statistics
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from tests.support.cluster import NetworkNamespace, PrivateMariaDB, PrivateRedis, TierProcess, wait_until
from tests.support.gateway import CLUSTER_LONG_SIDES, PASSWORD, publish_tiny_gallery
from tests.support.report import record

LONG = os.environ.get("VPR_TEST_LONG") == "1"
CLIENTS = int(os.environ.get("VPR_TEST_LOAD_CLIENTS", 32 if LONG else 8))
REQUESTS = int(os.environ.get("VPR_TEST_LOAD_REQUESTS", 200 if LONG else 50))
REQUESTS_PER_FAULT = 20  # answered after the fault began, at least
ROUTER_DEADLINE_S = 2.0
LONG_SIDES = ",".join(map(str, CLUSTER_LONG_SIDES))
MODEL = {"input_long_side": 64, "long_sides": LONG_SIDES}  # the test model, as every tier must have it


@dataclass
class Answer:
    query: int
    started: float
    seconds: float
    status: int
    keys: tuple[str, ...] = ()
    partial: bool = False
    error: str = ""


@dataclass
class Cluster:
    root: Path
    redis: PrivateRedis
    mariadb: PrivateMariaDB
    milan_link: NetworkNamespace
    embedders: list[TierProcess]
    shards: dict[str, list[TierProcess]]
    routers: list[TierProcess]
    gateway: TierProcess
    key: str
    queries: list[bytes]
    expected: dict[int, tuple[str, ...]] = field(default_factory=dict)

    @property
    def processes(self) -> list[TierProcess]:
        return [
            *self.embedders,
            *(s for replicas in self.shards.values() for s in replicas),
            *self.routers,
            self.gateway,
        ]


def _query_images(items: dict) -> list[bytes]:
    """Gallery images cropped and shifted a little: each finds its own place."""
    queries = []
    for city in items:
        for _, path in items[city][:4]:
            pixels = np.asarray(Image.open(path).convert("RGB"))[5:, 7:]
            buffer = io.BytesIO()
            Image.fromarray(np.ascontiguousarray(pixels)).save(buffer, "JPEG", quality=92)
            queries.append(buffer.getvalue())
    return queries


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    from vpr.cluster.clients import BlockingEmbedderClient
    from vpr.gallery.store import GalleryStore

    root = tmp_path_factory.mktemp("load")
    logs = root / "logs"
    redis = PrivateRedis(root).start()
    mariadb = PrivateMariaDB(root).start()  # the gateway's accounts, keys and history
    # milan's one shard lives in a network namespace of its own, so that a test can cut its link
    milan_link = NetworkNamespace(1).create()
    started: list[TierProcess] = []

    def start(process: TierProcess) -> TierProcess:
        started.append(process)
        return process.start()

    try:
        # no descriptor cache: the load cycles over 12 photos, which would all be answered from it, and it is
        # the forward passes that the load is to reach
        embedders = [
            start(
                TierProcess(
                    "embedder", logs / f"embedder-{i}.log", engine="torch", threads=1, cache_memory_entries=0, **MODEL
                )
            )
            for i in range(2)
        ]
        store = GalleryStore(root / "gallery")
        with BlockingEmbedderClient(embedders[0].address, timeout_s=60) as client:
            items, _, _ = publish_tiny_gallery(store, root / "images", client)
        shard_settings = {"store_root": store.root, "watch_interval_s": 0.2, "grace_s": 0.5, **MODEL}
        shards = {
            "turin": [
                start(TierProcess("shard", logs / f"shard-turin-{i}.log", city="turin", **shard_settings))
                for i in range(2)
            ],
            "milan": [
                start(
                    TierProcess("shard", logs / "shard-milan.log", city="milan", namespace=milan_link, **shard_settings)
                )
            ],
        }
        shards_file = root / "shards.json"
        shards_file.write_text(
            '{"shards": ['
            + ",".join(
                f'{{"city": "{city}", "addresses": [{",".join(chr(34) + s.address + chr(34) for s in replicas)}]}}'
                for city, replicas in shards.items()
            )
            + "]}"
        )
        routers = [
            start(
                TierProcess(
                    "router",
                    logs / f"router-{i}.log",
                    shards_file=shards_file,
                    cache_redis_url=redis.url,
                    info_refresh_s=0.5,
                    registry_refresh_s=0.5,
                    reconnect_backoff_max_s=0.2,
                    request_deadline_s=ROUTER_DEADLINE_S,
                    shard_deadline_s=1.0,
                    grace_s=0.5,
                )
            )
            for i in range(2)
        ]
        gateway = start(
            TierProcess(
                "gateway",
                logs / "gateway.log",
                embedder_addr=",".join(e.address for e in embedders),
                router_addr=",".join(r.address for r in routers),
                store_root=store.root,
                database_url=mariadb.url,
                storage_dir=root / "storage",
                redis_url=redis.url,
                admin_username="admin",
                admin_password=PASSWORD,
                key_rate_limit=1_000_000,  # the load's key is not what is being limited here
                argon2_time_cost=1,
                argon2_memory_kib=8,
                argon2_parallelism=1,
                router_timeout_s=ROUTER_DEADLINE_S + 3,
                log_level="INFO",  # the access log too: the secrets test reads it
            )
        )
        base = f"http://{gateway.address}"
        with httpx.Client(base_url=base, timeout=10) as client:
            client.post("/api/v1/auth/login", json={"username": "admin", "password": PASSWORD}).raise_for_status()
            key = client.post("/api/v1/me/keys", json={"name": "load"}).raise_for_status().json()["key"]
        yield Cluster(root, redis, mariadb, milan_link, embedders, shards, routers, gateway, key, _query_images(items))
    finally:
        for process in reversed(started):
            process.stop()
        redis.stop()
        mariadb.stop()
        milan_link.delete()


def search(client: httpx.Client, cluster: Cluster, query: int) -> Answer:
    started = time.monotonic()
    try:
        response = client.post(
            "/api/v1/search",
            headers={"X-API-Key": cluster.key},
            files={"files": (f"q{query}.jpg", cluster.queries[query], "image/jpeg")},
            data={"num_predictions": "5"},
        )
    except httpx.HTTPError as error:
        return Answer(query, started, time.monotonic() - started, 0, error=f"{type(error).__name__}: {error}")
    seconds = time.monotonic() - started
    if response.status_code != 200:
        return Answer(query, started, seconds, response.status_code, error=response.text[:300])
    [entry] = response.json()["results"]
    keys = tuple(p["item_key"] for p in entry["predictions"])
    return Answer(query, started, seconds, 200, keys, partial=bool(entry["coverage"]["failed"]))


class Load:
    """`clients` threads searching back to back, cycling over the queries, until stopped or `each` done."""

    def __init__(self, cluster: Cluster, clients: int, each: int | None = None):
        self.cluster, self.clients, self.each = cluster, clients, each
        self.answers: list[Answer] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._pool = ThreadPoolExecutor(clients)
        self._futures = []

    def _client(self, number: int) -> None:
        with httpx.Client(base_url=f"http://{self.cluster.gateway.address}", timeout=30) as client:
            sent = 0
            while not self._stop.is_set() and (self.each is None or sent < self.each):
                answer = search(client, self.cluster, (number + sent) % len(self.cluster.queries))
                with self._lock:
                    self.answers.append(answer)
                sent += 1

    def __enter__(self) -> Load:
        self.started = time.monotonic()
        self._futures = [self._pool.submit(self._client, n) for n in range(self.clients)]
        return self

    def wait(self) -> None:
        for future in self._futures:
            future.result()
        self.seconds = time.monotonic() - self.started

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self.wait()
        self._pool.shutdown()

    def since(self, moment: float) -> list[Answer]:
        with self._lock:
            return [a for a in self.answers if a.started >= moment]

    def wait_answers_since(self, moment: float, count: int, timeout_s: float = 60.0) -> list[Answer]:
        wait_until(lambda: len(self.since(moment)) >= count, timeout_s, 0.05, f"{count} answers")
        return self.since(moment)


def wrong(cluster: Cluster, answers: list[Answer]) -> list[Answer]:
    return [a for a in answers if a.status == 200 and not a.partial and a.keys != cluster.expected[a.query]]


def failed(answers: list[Answer]) -> list[Answer]:
    return [a for a in answers if a.status != 200]


@pytest.fixture(scope="module")
def baseline(cluster):
    """Each query's fault-free answer, then a warm-up round; returns every process's RSS after warm-up."""
    with httpx.Client(base_url=f"http://{cluster.gateway.address}", timeout=30) as client:
        for query in range(len(cluster.queries)):
            answer = search(client, cluster, query)
            assert answer.status == 200 and not answer.partial, answer
            cluster.expected[query] = answer.keys
    with Load(cluster, CLIENTS, each=10) as warm_up:
        warm_up.wait()
    assert not failed(warm_up.answers) and not wrong(cluster, warm_up.answers)
    return {p.log_path.stem: p.rss_bytes() for p in cluster.processes}


def test_load_answers_everything_right_and_memory_stays_flat(cluster, baseline):
    with Load(cluster, CLIENTS, each=REQUESTS) as load:
        load.wait()
    answers = load.answers
    latencies = sorted(a.seconds for a in answers)
    p50 = statistics.median(latencies)
    p99 = latencies[min(len(latencies) - 1, int(0.99 * len(latencies)))]
    growth = {p.log_path.stem: p.rss_bytes() / baseline[p.log_path.stem] for p in cluster.processes}
    record(
        "load",
        {
            "clients": CLIENTS,
            "requests": len(answers),
            "failed": len(failed(answers)),
            "wrong": len(wrong(cluster, answers)),
            "p50_ms": round(p50 * 1000, 1),
            "p99_ms": round(p99 * 1000, 1),
            "per_s": round(len(answers) / load.seconds, 1),
            "max_rss_growth": f"{max(growth.values()):.3f} ({max(growth, key=growth.get)})",
        },
    )
    assert len(answers) == CLIENTS * REQUESTS
    assert not failed(answers), failed(answers)[:3]
    assert not wrong(cluster, answers) and not any(a.partial for a in answers)
    assert all(ratio <= 1.10 for ratio in growth.values()), growth


def _recovered(load: Load, cluster: Cluster, since: float) -> float:
    """Seconds from `since` until the first of 5 answers in a row that are whole and right."""

    def streak() -> float | None:
        run = 0
        for answer in load.since(since):
            good = answer.status == 200 and not answer.partial and answer.keys == cluster.expected[answer.query]
            run = run + 1 if good else 0
            if run == 5:
                return answer.started + answer.seconds - since
        return None

    return wait_until(streak, 60, 0.05, "5 whole, right answers in a row")


def _fault(cluster: Cluster, name: str, inject, restore, *, allow_partial: bool = False) -> tuple[dict, list]:
    """Inject a fault under load, keep it until REQUESTS_PER_FAULT answers began after it, restore, recover."""
    with Load(cluster, CLIENTS) as load:
        load.wait_answers_since(load.started, CLIENTS)  # load is flowing
        began = time.monotonic()
        inject()
        load.wait_answers_since(began, REQUESTS_PER_FAULT)
        restored = time.monotonic()
        restore()
        recovery_s = _recovered(load, cluster, restored)
    during = load.since(began)
    row = {
        "fault": name,
        "sent": len(during),
        "failed": len(failed(during)),
        "partial": sum(a.partial for a in during),
        "wrong": len(wrong(cluster, during)),
        "recovery_s": round(recovery_s, 2),
    }
    record("faults", row)
    assert not failed(during), [(a.status, a.error) for a in failed(during)][:3]
    assert not wrong(cluster, during)
    if not allow_partial:
        assert not row["partial"], row
    return row, during


def test_a_killed_shard_replica_fails_nothing_and_rejoins(cluster, baseline):
    replica = cluster.shards["turin"][0]
    _fault(cluster, "kill -9 a turin shard replica", replica.kill, replica.start)


def test_a_killed_embedder_replica_fails_nothing_and_rejoins(cluster, baseline):
    replica = cluster.embedders[1]
    _fault(cluster, "kill -9 an embedder replica", replica.kill, replica.start)


def test_a_killed_router_replica_fails_nothing_and_rejoins(cluster, baseline):
    replica = cluster.routers[0]
    _fault(cluster, "kill -9 a router replica", replica.kill, replica.start)


def test_redis_killed_and_restarted_fails_nothing(cluster, baseline):
    def kill():
        cluster.redis.process.kill()
        cluster.redis.process.wait(10)

    _fault(cluster, "kill -9 Redis, restart it", kill, cluster.redis.start)


def test_a_mariadb_restart_keeps_key_searches_answering_and_the_rest_says_retry(cluster, baseline):
    """MariaDB killed and started again under load: API-key searches keep answering (keys the database
    confirmed moments ago stand in), a request that needs the database answers 503 with Retry-After at
    once, never a 500 or a hang, and once the server is back the gateway reconnects by itself."""
    base = f"http://{cluster.gateway.address}"
    headers = {"X-API-Key": cluster.key}
    refused = []

    def kill():
        cluster.mariadb.kill()
        with httpx.Client(base_url=base, timeout=10) as client:
            started = time.monotonic()
            response = client.get("/api/v1/me/keys", headers=headers)
            refused.append((response.status_code, response.headers.get("retry-after"), time.monotonic() - started))

    _fault(cluster, "kill -9 MariaDB, restart it", kill, cluster.mariadb.start)
    [(status, retry_after, seconds)] = refused
    assert status == 503 and retry_after and seconds < 5, refused
    with httpx.Client(base_url=base, timeout=10) as client:
        wait_until(lambda: client.get("/api/v1/me/keys", headers=headers).status_code == 200, 30, 0.2, "a reconnect")


def test_a_hung_shard_is_answered_around_within_the_deadline(cluster, baseline):
    """milan has one replica: SIGSTOPped, its city is missing from coverage, and each answer still comes
    within the router's deadline plus 1 s."""
    [milan] = cluster.shards["milan"]
    row, during = _fault(cluster, "SIGSTOP the milan shard", milan.pause, milan.resume, allow_partial=True)
    assert row["partial"] > 0
    slowest = max(a.seconds for a in during)
    assert slowest <= ROUTER_DEADLINE_S + 1.0, f"an answer took {slowest:.2f}s"


def test_a_shard_whose_link_is_cut_is_answered_around_within_the_deadline(cluster, baseline):
    """The same, with milan running but unreachable: its veth link goes down (no reset, packets stop)."""
    row, during = _fault(
        cluster, "cut the milan shard's link", cluster.milan_link.cut, cluster.milan_link.mend, allow_partial=True
    )
    assert row["partial"] > 0
    slowest = max(a.seconds for a in during)
    assert slowest <= ROUTER_DEADLINE_S + 1.0, f"an answer took {slowest:.2f}s"


def test_a_gallery_build_killed_midway_leaves_the_previous_version_serving(cluster, baseline):
    """A build of a new turin version through the embedders, killed while it embeds: CURRENT still names the
    old version, which opens with its checksums intact, and no answer changed meanwhile."""
    import subprocess
    import sys

    from tests.support.factories import textured_image
    from tests.support.gateway import jpeg_bytes
    from vpr.gallery.store import GalleryStore

    store = GalleryStore(cluster.root / "gallery")
    before = store.current_version("turin")
    images = cluster.root / "rebuild"
    images.mkdir()
    rows = []
    for i in range(400):  # enough that embedding them takes a while
        path = images / f"r{i:03d}.jpg"
        path.write_bytes(jpeg_bytes(textured_image(5000 + i, 96, 128)))
        rows.append(f"{path},{45.07 + i * 1e-4},7.68\n")
    manifest = cluster.root / "rebuild.csv"
    manifest.write_text("path,lat,lng\n" + "".join(rows))
    script = (
        "import sys; from vpr.api import VPR; from vpr.cluster.remote import RemoteEmbedder;"
        "VPR(sys.argv[2], embedder=RemoteEmbedder(sys.argv[1]), progress=True).build('turin', sys.argv[3])"
    )
    progress = cluster.root / "logs" / "rebuild.log"
    with Load(cluster, CLIENTS) as load, open(progress, "wb") as log:
        build = subprocess.Popen(
            [sys.executable, "-c", script, cluster.embedders[0].address, str(store.root), str(manifest)],
            stdout=log,
            stderr=log,
        )
        wait_until(
            lambda: b"embedding turin" in progress.read_bytes() or build.poll() is not None,
            60,
            0.05,
            "the build embedding",
        )
        began = time.monotonic()
        time.sleep(0.5)
        assert build.poll() is None, progress.read_text()[-2000:]
        build.kill()
        build.wait(10)
        load.wait_answers_since(began, REQUESTS_PER_FAULT)
    during = load.since(began)
    assert store.current_version("turin") == before
    assert store.open("turin").version == before  # every checksum verified
    record(
        "faults",
        {
            "fault": "kill -9 a gallery build midway",
            "sent": len(during),
            "failed": len(failed(during)),
            "partial": sum(a.partial for a in during),
            "wrong": len(wrong(cluster, during)),
            "recovery_s": 0.0,
        },
    )
    assert not failed(during) and not wrong(cluster, during)


def test_no_log_of_the_run_holds_a_secret_it_used(cluster, baseline):
    """Every process's log of the whole run, access logs included: the admin password and the API key the
    load sent in every request appear in none (last in this module, so it sees every test's traffic)."""
    with httpx.Client(base_url=f"http://{cluster.gateway.address}", timeout=30) as client:
        for name in ("apiKey", "APIKey", "apikey", "api%4Bey", "%61%70%69%4b%65%79"):  # and percent-encoded names
            response = client.get(f"/api/v1/me?{name}={cluster.key}")
            assert response.status_code == 200, (name, response.text)
    logs = sorted((cluster.root / "logs").glob("*.log"))
    assert any(log.name == "gateway.log" and log.stat().st_size for log in logs)
    for log in logs:
        text = log.read_text(errors="replace")
        # A key is vpr_<prefix>_<secret>, and the secret may itself hold "_".
        for secret in (PASSWORD, cluster.key, cluster.key.split("_", 2)[2]):
            assert secret not in text, f"{log.name} holds a secret"
