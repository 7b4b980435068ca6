"""The metrics in a real Prometheus: Debian's `prometheus` scrapes a cluster of real tier processes through
deploy/prometheus/prometheus.yml (its compose jobs pointed at loopback ports), evaluates alerts.yml, and the
test asks it, over its HTTP API, every query the Grafana dashboard makes.

The cluster: an embedder, two turin shard replicas and one milan shard, a router (its answer cache in a private
Redis) and a gateway whose /metrics wants the bearer token. Traffic is driven until Prometheus has seen each
kind of event a panel plots: searches (cache misses, then hits), hedges (one turin replica paused), cache errors
(the cache's Redis stopped), partial answers and a shard down (milan killed), the last also firing VprShardDown.

promtool checks the config and the rules and runs alerts_test.yml. VPR_TEST_REQUIRE_PROMETHEUS=1 (`make test`)
makes a missing prometheus a failure instead of a skip.
"""

from __future__ import annotations

import io
import itertools
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from tests.support import prometheus as prom
from tests.support.cluster import PrivateRedis, TierProcess, free_port, wait_until
from tests.support.gateway import CLUSTER_LONG_SIDES, METRICS_TOKEN, PASSWORD, publish_tiny_gallery

MISSING = prom.missing()
if MISSING and os.environ.get("VPR_TEST_REQUIRE_PROMETHEUS") == "1":
    raise RuntimeError(f"the Prometheus tests must run here (VPR_TEST_REQUIRE_PROMETHEUS=1), but {MISSING}")
pytestmark = pytest.mark.skipif(MISSING is not None, reason=str(MISSING))

HEDGE_WINDOW = 8
SCRAPE = "1s"  # scrapes and rule evaluations; production's 15s would make the test minutes long
MODEL = {"input_long_side": 64, "long_sides": ",".join(map(str, CLUSTER_LONG_SIDES))}


@dataclass
class Cluster:
    embedder: TierProcess
    turin: list[TierProcess]
    milan: TierProcess
    router: TierProcess
    gateway: TierProcess
    cache_redis: PrivateRedis
    key: str
    images: list[Path]

    def metrics_address(self, process: TierProcess) -> str:
        return f"127.0.0.1:{process.env[f'VPR_{process.tier.upper()}_METRICS_PORT']}"


def _tier(name: str, log: Path, **settings) -> TierProcess:
    return TierProcess(name, log, metrics_port=free_port(), **settings)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    from vpr.cluster.clients import BlockingEmbedderClient
    from vpr.gallery.store import GalleryStore

    root = tmp_path_factory.mktemp("prometheus-cluster")
    logs = root / "logs"
    cache_redis = PrivateRedis(root).start()  # the router's cache: stopped later, for cache errors
    limits_redis = PrivateRedis(root).start()  # the gateway's rate limits: stays up
    started: list[TierProcess] = []

    def start(process: TierProcess) -> TierProcess:
        started.append(process)
        return process.start()

    try:
        embedder = start(_tier("embedder", logs / "embedder.log", engine="torch", threads=1, **MODEL))
        store = GalleryStore(root / "gallery")
        with BlockingEmbedderClient(embedder.address, timeout_s=60) as client:
            items, _, _ = publish_tiny_gallery(store, root / "images", client)
        shard = {"store_root": store.root, "watch_interval_s": 0, "grace_s": 0.5, **MODEL}
        turin = [start(_tier("shard", logs / f"shard-turin-{i}.log", city="turin", **shard)) for i in range(2)]
        milan = start(_tier("shard", logs / "shard-milan.log", city="milan", **shard))
        shards_file = root / "shards.json"
        shards = {"turin": turin, "milan": [milan]}
        shards_file.write_text(
            json.dumps({"shards": [{"city": c, "addresses": [s.address for s in r]} for c, r in shards.items()]})
        )
        router = start(
            _tier(
                "router",
                logs / "router.log",
                shards_file=shards_file,
                cache_redis_url=cache_redis.url,
                cache_retry_s=0.2,  # after a Redis error, try again soon: one error per scrape at least
                hedge_min_samples=4,  # hedging starts after a few searches, not the default 16
                hedge_window=HEDGE_WINDOW,
                # A replica found silent by an Info call is asked last, so no search hedges around it any
                # more: the refresh must come well after the searches that hedge (a loaded CI machine
                # takes a second or more a search).
                info_refresh_s=10,
                reconnect_backoff_max_s=0.2,
                grace_s=0.5,
            )
        )
        gateway = start(
            TierProcess(
                "gateway",
                logs / "gateway.log",
                embedder_addr=embedder.address,
                router_addr=router.address,
                store_root=store.root,
                database_url=f"sqlite:///{root / 'gateway.db'}",
                storage_dir=root / "storage",
                redis_url=limits_redis.url,
                admin_username="admin",
                admin_password=PASSWORD,
                key_rate_limit=1_000_000,
                argon2_time_cost=1,
                argon2_memory_kib=8,
                argon2_parallelism=1,
                metrics_token=METRICS_TOKEN,
            )
        )
        with httpx.Client(base_url=f"http://{gateway.address}", timeout=10) as client:
            client.post("/api/v1/auth/login", json={"username": "admin", "password": PASSWORD}).raise_for_status()
            key = client.post("/api/v1/me/keys", json={"name": "prometheus"}).raise_for_status().json()["key"]
        images = [path for city in items for _, path in items[city]]
        yield Cluster(embedder, turin, milan, router, gateway, cache_redis, key, images)
    finally:
        for process in reversed(started):
            process.stop()
        cache_redis.stop()
        limits_redis.stop()


@pytest.fixture(scope="module")
def prometheus(cluster, tmp_path_factory):
    folder = tmp_path_factory.mktemp("prometheus")
    token_file = folder / "gateway-metrics-token"
    token_file.write_text(METRICS_TOKEN)
    targets = {
        "embedder:9100": [cluster.metrics_address(cluster.embedder)],
        "shard-turin:9100": [cluster.metrics_address(s) for s in cluster.turin],
        "shard-milan-p0:9100": [cluster.metrics_address(cluster.milan)],  # the test cluster's milan is whole
        "shard-milan-p1:9100": [],
        "shard-rome:9100": [],  # the test cluster has no rome shard
        "router:9100": [cluster.metrics_address(cluster.router)],
        "gateway:8080": [cluster.gateway.address],
    }
    # A 3s hold: two scrapes missed in a row (a busy machine) make an alert pending, never firing.
    config = prom.local_config(targets, token_file, [prom.quick_rules(folder, hold="3s")], SCRAPE)
    server = prom.PrometheusServer(folder, config)
    check = prom.promtool("check", "config", str(server.config_file))
    assert check.returncode == 0, check.stdout + check.stderr
    server.start()
    try:
        wait_until(lambda: _all_up(server, 6), 30, 0.5, "every target scraped and up")
        yield server
    finally:
        server.stop()


def _all_up(server: prom.PrometheusServer, count: int) -> bool:
    targets = server.targets()
    return len(targets) == count and all(t["health"] == "up" for t in targets)


class Searcher:
    """Gallery images, each time cropped a little differently (a fresh query: a router cache miss), or the
    same crop again (a hit)."""

    def __init__(self, cluster: Cluster):
        self.cluster = cluster
        self.client = httpx.Client(base_url=f"http://{cluster.gateway.address}", timeout=30)
        self.crops = itertools.count()

    def query(self, crop: int) -> bytes:
        path = self.cluster.images[crop % len(self.cluster.images)]
        shift = crop // len(self.cluster.images)
        pixels = np.asarray(Image.open(path).convert("RGB"))[shift % 9 :, (shift // 9) % 9 :]
        buffer = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(pixels)).save(buffer, "JPEG", quality=92)
        return buffer.getvalue()

    def search(self, crop: int | None = None) -> dict:
        crop = next(self.crops) if crop is None else crop
        response = self.client.post(
            "/api/v1/search",
            headers={"X-API-Key": self.cluster.key},
            files={"files": (f"q{crop}.jpg", self.query(crop), "image/jpeg")},
            data={"num_predictions": "3"},
        )
        assert response.status_code == 200, response.text[:500]
        [entry] = response.json()["results"]
        return entry


def _drive(server: prom.PrometheusServer, action, expr: str, timeout_s: float = 30.0) -> None:
    """Repeat `action` until Prometheus, scraping the cluster, reports `expr` above zero."""
    deadline = time.monotonic() + timeout_s
    while not server.positive(expr):
        if time.monotonic() > deadline:
            raise AssertionError(f"{expr} still not above zero after {timeout_s}s")
        action()


@pytest.fixture(scope="module")
def exercised(cluster, prometheus):
    """The cluster after every event the dashboard plots, milan's shard killed last."""
    searcher = Searcher(cluster)
    try:
        _drive(prometheus, searcher.search, 'sum(rate(vpr_rpc_requests_total{tier="shard", code="OK"}[1m]))')
        _drive(prometheus, lambda: searcher.search(crop=0), "sum(rate(vpr_router_cache_hits_total[5m]))")
        # A paused turin replica answers nothing: searches asking it first hedge to the other one, once
        # the router knows turin's latencies (hedge_min_samples fresh searches, none of them cache hits).
        for _ in range(HEDGE_WINDOW):
            searcher.search()
        cluster.turin[1].pause()
        try:
            _drive(prometheus, searcher.search, "sum(rate(vpr_router_hedges_total[5m]))")
        finally:
            cluster.turin[1].resume()
        cluster.cache_redis.stop()
        _drive(prometheus, searcher.search, "sum(rate(vpr_router_cache_errors_total[5m]))")
        # Everything up again before milan goes (the paused replica missed scrapes: its alert resolves).
        wait_until(lambda: _all_up(prometheus, 6), 15, 0.5, "every target up again")
        wait_until(lambda: not prometheus.alerts("VprShardDown"), 15, 0.5, "no shard down")
        cluster.milan.kill()
        partial = searcher.search()
        assert [f["city"] for f in partial["coverage"]["failed"]] == ["milan"], partial["coverage"]
        _drive(prometheus, searcher.search, "sum(rate(vpr_router_partial_results_total[5m]))")
        yield
    finally:
        searcher.client.close()


def test_promtool_checks_the_rules_and_runs_their_unit_tests():
    checked = prom.promtool("check", "rules", str(prom.ALERTS))
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert "SUCCESS: 4 rules found" in checked.stdout
    tested = prom.promtool("test", "rules", str(prom.ALERTS_TEST))
    assert tested.returncode == 0, tested.stdout + tested.stderr


def test_every_dashboard_query_returns_data(exercised, prometheus):
    queries = prom.dashboard_queries()
    assert len(queries) >= 10
    empty, not_positive = [], []
    for title, expr in queries:
        samples = prometheus.query(expr)
        if not samples:
            empty.append(title)
        # Every rate() here counts an event the test caused, so some series of each is above zero; a single
        # series may read 0 (a counter born at its only increment, such as the CANCELLED hedge losers, has no
        # earlier sample to rise from), and a gauge (queue depth) may rightly read 0 when idle.
        elif not all(math.isfinite(v) for _, v in samples) or ("rate(" in expr and max(v for _, v in samples) <= 0):
            not_positive.append((title, samples))
    assert not empty, f"dashboard panels without data: {empty}"
    assert not not_positive, f"dashboard panels not above zero: {not_positive}"
    # The per-tier panel sees every gRPC tier under `tier` (the scrape's target label must not hide the metric's).
    [by_tier] = [expr for _, expr in queries if "vpr_rpc_requests_total" in expr]
    assert {labels["tier"] for labels, _ in prometheus.query(by_tier)} == {"embedder", "shard", "router"}


def test_the_gateway_is_scraped_with_its_bearer_token(exercised, prometheus):
    [gateway] = [t for t in prometheus.targets() if t["labels"]["job"] == "vpr-compose-gateway"]
    assert gateway["health"] == "up", gateway
    assert prometheus.positive('sum(vpr_gateway_requests_total{route="/api/v1/search"})')


def test_a_killed_shard_fires_shard_down_in_prometheus(exercised, cluster, prometheus):
    milan = cluster.metrics_address(cluster.milan)

    def milan_alert():
        return [a for a in prometheus.alerts("VprShardDown") if a["labels"]["instance"] == milan]

    [alert] = wait_until(lambda: [a for a in milan_alert() if a["state"] == "firing"], 20, 0.5, "VprShardDown")
    assert alert["labels"]["tier"] == "shard" and alert["labels"]["severity"] == "page"
    # only the dead shard: the live replicas and the other tiers stay quiet
    firing = {a["labels"]["instance"] for a in prometheus.alerts("VprShardDown") if a["state"] == "firing"}
    assert firing == {milan}
    assert prometheus.query(f'ALERTS{{alertname="VprShardDown", alertstate="firing", instance="{milan}"}}')
