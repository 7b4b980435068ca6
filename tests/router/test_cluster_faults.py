"""Faults under load: a shard killed and restarted, a private Redis stopped and restarted, a publish."""

from __future__ import annotations

import json
import time
import uuid

import numpy as np
import pytest
import redis
from prometheus_client import REGISTRY

from services.router.config import RouterSettings
from services.router.server import create_server as create_router
from services.shard.config import ShardSettings
from tests.support.cluster import (
    PrivateRedis,
    QueryStream,
    publish,
    random_city,
    router_request,
    shard_process,
    unit_rows,
    wait_until,
)
from vpr.cluster.clients import RouterClient
from vpr.gallery.store import GalleryStore

FAST_REFRESH = {
    "info_refresh_s": 0.1,
    "registry_refresh_s": 0.1,
    "reconnect_backoff_max_s": 0.2,
    "shard_deadline_s": 1.0,
    "request_deadline_s": 2.0,
    "grace_s": 0,
}


@pytest.fixture
def store(tmp_path):
    store = GalleryStore(tmp_path / "store")
    rng = np.random.default_rng(99)
    for city in ("turin", "milan"):
        publish(store, city, *random_city(rng, city, 200))
    return store


@pytest.fixture
def start_router(loop, tmp_path):
    started = []

    def start(layout: dict[str, list[str]], **fields):
        path = tmp_path / f"shards-{len(started)}.json"
        path.write_text(json.dumps({"shards": [{"city": c, "addresses": a} for c, a in layout.items()]}))
        settings = RouterSettings(shards_file=path, **{**FAST_REFRESH, **fields})

        async def make():
            router = create_router(settings)
            port = router.port
            await router.start()
            return router, RouterClient(f"127.0.0.1:{port}", timeout_s=5)

        router, client = loop.run(make())
        started.append((router, client))
        return router, client

    yield start
    for router, client in started:
        loop.run(client.close())
        loop.run(router.stop(0))


def _full(response) -> bool:
    return not response.coverage.failed and sorted(response.coverage.answered) == sorted(response.coverage.asked)


def test_a_killed_shard_shows_in_coverage_and_returns_after_restart(loop, store, start_router):
    turin, turin_address = loop.start_shard(
        ShardSettings(verify_model=False, store_root=store.root, city="turin", watch_interval_s=0, grace_s=0)
    )
    milan = shard_process(store.root, "milan", watch_interval_s=0).start()
    try:
        _, client = start_router({"turin": [turin_address], "milan": [milan.address]}, cache_memory_entries=0)
        requests = [router_request(unit_rows(np.random.default_rng(seed), 2), 5) for seed in range(3)]
        with QueryStream(loop, client, requests) as stream:
            stream.wait_for(_full, what="full coverage")
            milan.kill()
            missing = stream.wait_for(lambda r: r.coverage.failed, what="coverage naming the killed shard")
            assert [(f.city, f.address) for f in missing.coverage.failed] == [("milan", milan.address)]
            assert missing.coverage.failed[0].reason.split(":")[0] in ("UNAVAILABLE", "DEADLINE_EXCEEDED")
            assert list(missing.coverage.answered) == ["turin"] and all(len(h.hits) == 5 for h in missing.results)
            killed_at = time.monotonic()
            milan.start()  # same port; the router is not restarted
            stream.wait_for(_full, what="full coverage after the restart")
            answered_meanwhile = stream.since(killed_at)
        assert not stream.errors
        assert all("turin" in r.coverage.answered for r in answered_meanwhile)
        assert all(_full(r) or [f.city for f in r.coverage.failed] == ["milan"] for r in answered_meanwhile)
    finally:
        milan.stop()
        loop.run(turin.stop(0))


def test_redis_cache_outage_never_fails_a_query_and_hits_resume(loop, store, start_router, tmp_path):
    private = PrivateRedis(tmp_path).start()
    turin, turin_address = loop.start_shard(
        ShardSettings(verify_model=False, store_root=store.root, city="turin", watch_interval_s=0, grace_s=0)
    )
    try:
        _, client = start_router(
            {"turin": [turin_address]}, cache_redis_url=private.url, cache_retry_s=0.1, cache_timeout_s=0.2
        )
        requests = [router_request(unit_rows(np.random.default_rng(seed), 1), 3) for seed in range(2)]
        errors_before = REGISTRY.get_sample_value("vpr_router_cache_errors_total") or 0.0
        with QueryStream(loop, client, requests) as stream:
            stream.wait_for(lambda r: r.cached, what="a cache hit")
            private.stop()
            down_at = time.monotonic()
            wait_until(
                lambda: (REGISTRY.get_sample_value("vpr_router_cache_errors_total") or 0) > errors_before,
                5,
                what="cache errors counted",
            )
            stream.wait_for(lambda r: not r.cached and _full(r), what="uncached answers while Redis is down")
            assert all(not r.cached for r in stream.since(down_at + 0.05))
            private.start()  # same port, empty
            stream.wait_for(lambda r: r.cached, what="cache hits after Redis is back")
        assert not stream.errors
    finally:
        private.stop()
        loop.run(turin.stop(0))


def test_publishing_while_querying_fails_nothing_and_never_serves_the_old_version(loop, store, start_router):
    turin, turin_address = loop.start_shard(
        ShardSettings(verify_model=False, store_root=store.root, city="turin", watch_interval_s=0.05, grace_s=0)
    )
    try:
        _, client = start_router({"turin": [turin_address]})  # in-process LRU cache
        old = store.current_version("turin")
        rng = np.random.default_rng(5)
        requests = [router_request(unit_rows(rng, 2), 4) for _ in range(3)]
        requests.append(router_request(unit_rows(rng, 1), 4, bypass_cache=True))
        with QueryStream(loop, client, requests) as stream:
            stream.wait_for(lambda r: r.cached, what="cached answers of the old version")
            new = publish(store, "turin", *random_city(rng, "turin", 150), tag="b")
            wait_until(
                lambda: {s.gallery_version for s in loop.run(client.list_shards()).shards} == {new},
                10,
                what="the router seeing the new version",
            )
            seen_at = time.monotonic()
            stream.wait_for(lambda r: r.cached, what="cached answers of the new version")
            wait_until(lambda: len(stream.since(seen_at)) >= 12, 10, what="a dozen answers after the publish")
            after = stream.since(seen_at)
        assert not stream.errors
        assert old != new and after and any(r.cached for r in after) and any(not r.cached for r in after)
        for response in after:
            assert dict(response.gallery_versions) == {"turin": new}
            assert {hit.gallery_version for hits in response.results for hit in hits.hits} == {new}
    finally:
        loop.run(turin.stop(0))


def test_once_every_replica_serves_a_new_version_no_router_answers_from_the_old_one(
    loop, store, start_router, tmp_path
):
    """Two routers share a Redis cache; B still believes the old version (its Info refresh is far off). Once
    the shard serves the new version, as `gallery update` waits for, no answer of B comes from the old one,
    though the cache holds the old answer: a hit counts only for the versions the shards confirm now."""
    private = PrivateRedis(tmp_path).start()
    turin, turin_address = loop.start_shard(
        ShardSettings(verify_model=False, store_root=store.root, city="turin", watch_interval_s=0.05, grace_s=0)
    )
    try:
        shared = {"cache_redis_url": private.url, "cache_prefix": f"vpr:test:{uuid.uuid4().hex[:8]}:"}
        _, client_a = start_router({"turin": [turin_address]}, **shared)
        _, client_b = start_router({"turin": [turin_address]}, **shared, info_refresh_s=3600)
        request = router_request(unit_rows(np.random.default_rng(21), 2), 4)
        old = store.current_version("turin")
        loop.run(client_b.search(request))
        assert loop.run(client_b.search(request)).cached and loop.run(client_a.search(request)).cached
        new = publish(store, "turin", *random_city(np.random.default_rng(22), "turin", 120), tag="c")
        wait_until(
            lambda: {s.gallery_version for s in loop.run(client_a.list_shards()).shards} == {new},
            10,
            what="router A seeing the new version",
        )
        assert {s.gallery_version for s in loop.run(client_b.list_shards()).shards} == {old}  # B is behind
        for client in (client_b, client_a, client_b):
            response = loop.run(client.search(request))
            assert dict(response.gallery_versions) == {"turin": new}
            assert {hit.gallery_version for hits in response.results for hit in hits.hits} == {new}
        assert loop.run(client_b.search(request)).cached  # the new answer is cached in turn
    finally:
        private.stop()
        loop.run(turin.stop(0))


def test_sigterm_drains_and_deregisters(store):
    prefix = f"vpr:test:{uuid.uuid4().hex[:8]}:"
    shard = shard_process(store.root, "turin", registry_redis_url="redis://127.0.0.1:6379/0", registry_prefix=prefix)
    shard.start()
    client = redis.Redis.from_url("redis://127.0.0.1:6379/0")
    try:
        key = f"{prefix}turin:{shard.address}"
        wait_until(lambda: client.exists(key), 5, what="registration")
        assert shard.terminate() == 0
        assert not client.exists(key)
    finally:
        shard.stop()
        client.close()
