"""The router over real shards (real gRPC, ephemeral ports): exact merge, selection, refusals, hedging, cache."""

from __future__ import annotations

import asyncio
import json
import time
import uuid

import faiss
import grpc
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from prometheus_client import REGISTRY

from services.router.config import RouterSettings
from services.router.selection import distance_to_bbox_m
from services.router.server import create_server as create_router
from services.router.voting import vote
from services.shard.config import ShardSettings
from tests.support.cluster import CENTRES, DIM, MODEL_ID, publish, random_city, router_request, unit_rows, wait_until
from vpr.cluster.cache import MemoryCache
from vpr.cluster.clients import RouterClient
from vpr.gallery.store import GalleryStore
from vpr.geo import haversine_m
from vpr.v1 import common_pb2

CITIES = ("milan", "rome", "turin")


@pytest.fixture(scope="module")
def cluster(loop, tmp_path_factory):
    """Three cities, one shard each, and the union of their items for ground truth."""
    root = tmp_path_factory.mktemp("router-store")
    store = GalleryStore(root)
    rng = np.random.default_rng(2024)
    union = {"descriptors": [], "lat": [], "lng": [], "names": []}
    for city, count in zip(CITIES, (150, 120, 180)):
        descriptors, lat, lng = random_city(rng, city, count, spread_m=3000)
        publish(store, city, descriptors, lat, lng)
        union["descriptors"].append(descriptors)
        union["lat"].append(lat)
        union["lng"].append(lng)
        union["names"] += [(city, f"a{i}_0") for i in range(count)]
    shards = {}
    for city in CITIES:
        shards[city] = loop.start_shard(
            ShardSettings(verify_model=False, store_root=root, city=city, watch_interval_s=0, grace_s=0)
        )
    yield {
        "root": root,
        "store": store,
        "shards": shards,
        "descriptors": np.concatenate(union["descriptors"]),
        "lat": np.concatenate(union["lat"]),
        "lng": np.concatenate(union["lng"]),
        "names": union["names"],
    }
    for shard, _ in shards.values():
        loop.run(shard.stop(0))


@pytest.fixture(scope="module")
def make_router(loop, tmp_path_factory):
    """Start a router over {city: [addresses]}; returns (router server, RouterClient)."""
    started = []

    def make(layout: dict[str, list[str]] | None, **fields):
        shards_file = None
        if layout is not None:
            shards_file = tmp_path_factory.mktemp("router") / "shards.json"
            shards_file.write_text(json.dumps({"shards": [{"city": c, "addresses": a} for c, a in layout.items()]}))
        settings = RouterSettings(shards_file=shards_file, grace_s=0, **fields)

        async def start():
            router = create_router(settings)
            port = router.port
            await router.start()
            return router, RouterClient(f"127.0.0.1:{port}", timeout_s=5)

        router, client = loop.run(start())
        started.append((router, client))
        return router, client

    yield make
    for router, client in started:
        loop.run(client.close())
        loop.run(router.stop(0))


@pytest.fixture(scope="module")
def router(cluster, make_router):
    return make_router({city: [address] for city, (_, address) in cluster["shards"].items()}, cache_memory_entries=0)


def exact_union_search(cluster, queries, k, circle):
    """Ground truth: one faiss exact search over every city's items (radius filter by haversine_m)."""
    index = faiss.IndexFlatL2(DIM)
    index.add(cluster["descriptors"])
    params = None
    if circle is not None:
        allowed = np.flatnonzero(haversine_m(circle[0], circle[1], cluster["lat"], cluster["lng"]) <= circle[2])
        if len(allowed) == 0:
            return [[] for _ in queries]
        params = faiss.SearchParameters(sel=faiss.IDSelectorBatch(allowed.astype(np.int64)))
        k = min(k, len(allowed))
    distances, positions = index.search(queries, k, params=params)
    return [
        [(float(d), cluster["names"][p]) for d, p in zip(row_d, row_p) if p >= 0]
        for row_d, row_p in zip(distances, positions)
    ]


circles = st.one_of(
    st.none(),
    st.tuples(
        st.sampled_from(sorted(CENTRES)),
        st.floats(-0.05, 0.05),
        st.floats(-0.05, 0.05),
        st.sampled_from([50.0, 300.0, 1500.0, 5000.0, 150_000.0, 700_000.0]),
    ),
)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(1, 4), k=st.integers(1, 30), circle=circles)
def test_router_top_k_equals_one_exact_search_over_the_union(loop, cluster, router, seed, count, k, circle):
    queries = unit_rows(np.random.default_rng(seed), count)
    if circle is not None:
        city, dlat, dlng, radius_m = circle
        circle = (CENTRES[city][0] + dlat, CENTRES[city][1] + dlng, radius_m)
    response = loop.run(router[1].search(router_request(queries, k, circle=circle)))
    assert not response.coverage.failed
    expected = exact_union_search(cluster, queries, k, circle)
    assert len(response.results) == count
    for got, want in zip(response.results, expected):
        assert [(h.item.city, h.item.key) for h in got.hits] == [name for _, name in want]
        assert [h.distance for h in got.hits] == pytest.approx([d for d, _ in want], abs=1e-5)
    if circle is not None:  # only cities whose box the circle reaches are asked
        boxes = {city: cluster["store"].open(city).bounding_box() for city in CITIES}
        reached = sorted(
            c
            for c, b in boxes.items()
            if distance_to_bbox_m(circle[0], circle[1], common_pb2.BoundingBox(**b)) <= circle[2] + 0.01
        )
        assert sorted(response.coverage.asked) == reached


def test_distance_to_bbox_is_exact_against_a_dense_boundary_scan():
    rng = np.random.default_rng(3)
    box = common_pb2.BoundingBox(min_lat=45.0, max_lat=45.3, min_lng=7.5, max_lng=7.9)
    edge = np.linspace(0, 1, 20001)
    lats = np.concatenate([45.0 + 0.3 * edge, 45.0 + 0.3 * edge, np.full_like(edge, 45.0), np.full_like(edge, 45.3)])
    lngs = np.concatenate([np.full_like(edge, 7.5), np.full_like(edge, 7.9), 7.5 + 0.4 * edge, 7.5 + 0.4 * edge])
    for lat, lng in zip(rng.uniform(43, 48, 40), rng.uniform(5, 10, 40)):
        inside = 45.0 <= lat <= 45.3 and 7.5 <= lng <= 7.9
        brute = 0.0 if inside else float(haversine_m(lat, lng, lats, lngs).min())
        assert distance_to_bbox_m(lat, lng, box) == pytest.approx(brute, abs=0.05)
        # The exact distance is never more than any point on the box: no shard is skipped wrongly.
        assert distance_to_bbox_m(lat, lng, box) <= brute + 1e-6


def test_named_cities_and_unknown_city(loop, router):
    queries = unit_rows(np.random.default_rng(5), 2)
    response = loop.run(router[1].search(router_request(queries, 5, cities=["rome", "turin"])))
    assert sorted(response.coverage.asked) == ["rome", "turin"] == sorted(response.coverage.answered)
    assert {h.item.city for hits in response.results for h in hits.hits} <= {"rome", "turin"}
    assert set(response.gallery_versions) == {"rome", "turin"}
    with pytest.raises(grpc.aio.AioRpcError) as refused:
        loop.run(router[1].search(router_request(queries, 5, cities=["paris"])))
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "'paris'" in refused.value.details() and "milan, rome, turin" in refused.value.details()


def test_a_circle_far_from_every_city_asks_nobody(loop, router):
    response = loop.run(
        router[1].search(router_request(unit_rows(np.random.default_rng(6), 1), 5, circle=(60.0, 25.0, 1000.0)))
    )
    assert list(response.coverage.asked) == [] and len(response.results) == 1 and not response.results[0].hits


def test_model_id_mismatch_is_refused(loop, cluster, router, make_router):
    queries = unit_rows(np.random.default_rng(8), 1)
    with pytest.raises(grpc.aio.AioRpcError) as refused:
        loop.run(router[1].search(router_request(queries, model_id="other-model")))
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "model_id" in refused.value.details() and "other-model" in refused.value.details()
    assert MODEL_ID in refused.value.details()
    # A cluster whose shards disagree refuses to merge at all.
    descriptors, lat, lng = random_city(np.random.default_rng(9), "turin", 10)
    other_root = cluster["root"].parent / "other-model-store"
    publish(GalleryStore(other_root), "naples", descriptors, lat, lng, model_id="other-model")
    naples, naples_address = loop.start_shard(
        ShardSettings(verify_model=False, store_root=other_root, city="naples", watch_interval_s=0, grace_s=0)
    )
    try:
        _, mixed = make_router({"turin": [cluster["shards"]["turin"][1]], "naples": [naples_address]})
        with pytest.raises(grpc.aio.AioRpcError) as refused:
            loop.run(mixed.search(router_request(queries)))
        assert refused.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "other-model" in refused.value.details() and MODEL_ID in refused.value.details()
        shards = loop.run(mixed.list_shards()).shards
        assert {(s.city, s.model_id, s.healthy) for s in shards} == {
            ("turin", MODEL_ID, True),
            ("naples", "other-model", True),
        }
    finally:
        loop.run(naples.stop(0))


def test_memory_cache_serves_repeats_and_bypass_skips_it(loop, cluster, make_router):
    _, client = make_router({city: [address] for city, (_, address) in cluster["shards"].items()})
    queries = unit_rows(np.random.default_rng(10), 2)
    first = loop.run(client.search(router_request(queries, 5)))
    second = loop.run(client.search(router_request(queries, 5)))
    assert not first.cached and second.cached
    assert list(second.results) == list(first.results) and second.gallery_versions == first.gallery_versions
    assert not loop.run(client.search(router_request(queries, 5, bypass_cache=True))).cached
    assert not loop.run(client.search(router_request(queries, 6))).cached  # k is part of the key


def test_memory_cache_expires_and_evicts():
    now = [0.0]
    cache = MemoryCache(max_entries=2, ttl_s=10, clock=lambda: now[0])

    async def scenario():
        await cache.set_many({"a": b"1", "b": b"2"})
        assert await cache.get_many(["a"]) == [b"1"]
        await cache.set_many({"c": b"3"})  # evicts b, the least recently used
        assert await cache.get_many(["b", "a", "c"]) == [None, b"1", b"3"]
        now[0] = 11
        assert await cache.get_many(["a", "c"]) == [None, None]

    asyncio.run(scenario())


def _place_hit(distance, pano_id, city="turin"):
    return common_pb2.Hit(distance=distance, item=common_pb2.GalleryItem(city=city, pano_id=pano_id, key=pano_id))


def test_vote_ranks_places_by_crop_votes_then_distance():
    crops = [
        [_place_hit(0.10, "x"), _place_hit(0.30, "y")],
        [_place_hit(0.20, "y"), _place_hit(0.25, "z")],
        [_place_hit(0.05, "w"), _place_hit(0.40, "y"), _place_hit(0.41, "y")],
    ]
    ranked = vote(crops, 3)
    assert [h.item.pano_id for h in ranked] == ["y", "w", "x"]  # y: 3 votes; w beats x on distance
    assert ranked[0].distance == pytest.approx(0.20)


def test_the_cluster_votes_as_the_library_does(cluster, router):
    """ClusterSearcher (the router's vote_groups, a request per run of equal view counts) and LocalSearcher
    (the library's vote) give the same voted answers over the same store: one voting implementation."""
    from types import SimpleNamespace

    from vpr.cluster.remote import ClusterSearcher
    from vpr.search import LocalSearcher, SearchOptions

    rng = np.random.default_rng(7)
    descriptors = cluster["descriptors"]
    # query 0: 3 views near items 3, 3 and 200; query 1: 7 views near 10 or 11; query 2: 3 views, all near 300
    views = descriptors[[3, 3, 200, 10, 11, 10, 11, 10, 10, 11, 300, 300, 300]]
    views = views + 0.05 * rng.standard_normal(views.shape).astype(np.float32)
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    embedder = SimpleNamespace(model_id=MODEL_ID)
    options = SearchOptions(k=4, ranking="voting")
    remote = ClusterSearcher(f"127.0.0.1:{router[0].port}", embedder, timeout_s=10.0)
    local = LocalSearcher(cluster["store"], embedder)
    over_the_wire = remote.search_descriptors(views, options, views=[3, 7, 3])
    in_process = local.search_descriptors(views, options, views=[3, 7, 3])
    assert len(over_the_wire) == 3
    assert [[(p.city, p.item_key) for p in preds] for preds in over_the_wire] == [
        [(p.city, p.item_key) for p in preds] for preds in in_process
    ]
    assert [p.distance for p in over_the_wire[0]] == pytest.approx([p.distance for p in in_process[0]], abs=1e-5)
    names = cluster["names"]
    assert (over_the_wire[0][0].city, over_the_wire[0][0].item_key) == names[3]  # 2 of 3 views
    assert (over_the_wire[2][0].city, over_the_wire[2][0].item_key) == names[300]


def test_vote_groups_over_the_wire(loop, cluster, router):
    descriptors = cluster["descriptors"]
    crops = np.concatenate([descriptors[[3, 3, 4]] + 0.001, descriptors[[200, 201, 200]] + 0.001])
    response = loop.run(router[1].search(router_request(crops.astype(np.float32), 3, vote_groups=2)))
    assert len(response.results) == 2
    assert response.results[0].hits[0].item.key == "a3_0" and response.results[1].hits[0].item.key == "a50_0"
    with pytest.raises(grpc.aio.AioRpcError) as refused:
        loop.run(router[1].search(router_request(crops[:5].astype(np.float32), 3, vote_groups=2)))
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "vote_groups" in refused.value.details()


def _metric(name, **labels) -> float:
    return REGISTRY.get_sample_value(name, labels) or 0.0


def test_a_slow_replica_triggers_a_hedge_to_the_second(loop, cluster, make_router):
    slow = {"on": False}

    async def maybe_slow(request):
        if slow["on"]:
            await asyncio.sleep(1.5)

    settings = ShardSettings(
        verify_model=False, store_root=cluster["root"], city="turin", watch_interval_s=0, grace_s=0
    )
    replica, replica_address = loop.start_shard(settings, before_search=maybe_slow)
    try:
        _, client = make_router(
            {"turin": [cluster["shards"]["turin"][1], replica_address]},
            cache_memory_entries=0,
            hedge_min_samples=8,
            hedge_min_delay_s=0.05,
            shard_deadline_s=3,
            request_deadline_s=3,
        )
        queries = unit_rows(np.random.default_rng(11), 1)
        for _ in range(12):  # both replicas fast: the window learns the city's latency
            assert not loop.run(client.search(router_request(queries, 3))).coverage.failed
        before = _metric("vpr_router_hedges_total", city="turin")
        slow["on"] = True
        hedged, worst = 0, 0.0
        for _ in range(4):  # round-robin: at least two of these start on the slow replica
            started = time.perf_counter()
            response = loop.run(client.search(router_request(queries, 3)))
            worst = max(worst, time.perf_counter() - started)
            assert list(response.coverage.answered) == ["turin"] and not response.coverage.failed
            hedged += response.coverage.hedged
        assert hedged >= 2 and worst < 1.0
        assert _metric("vpr_router_hedges_total", city="turin") - before == hedged
    finally:
        loop.run(replica.stop(0))


def test_failover_to_the_next_replica_when_one_is_gone(loop, cluster, make_router):
    settings = ShardSettings(verify_model=False, store_root=cluster["root"], city="rome", watch_interval_s=0, grace_s=0)
    replica, replica_address = loop.start_shard(settings)
    router, client = make_router(
        {"rome": [replica_address, cluster["shards"]["rome"][1]]}, cache_memory_entries=0, hedge_enabled=False
    )
    loop.run(replica.stop(0))
    queries = unit_rows(np.random.default_rng(12), 1)
    for _ in range(4):
        response = loop.run(client.search(router_request(queries, 3)))
        assert list(response.coverage.answered) == ["rome"] and not response.coverage.failed
    statuses = {s.address: s.healthy for s in loop.run(client.list_shards()).shards}
    assert statuses == {replica_address: False, cluster["shards"]["rome"][1]: True}


def test_shards_registered_in_redis_are_discovered(loop, cluster, make_router):
    prefix = f"vpr:test:{uuid.uuid4().hex[:8]}:"
    url = "redis://127.0.0.1:6379/0"
    settings = ShardSettings(
        verify_model=False,
        store_root=cluster["root"],
        city="milan",
        watch_interval_s=0,
        grace_s=0,
        registry_redis_url=url,
        registry_prefix=prefix,
        registry_ttl_s=5,
    )
    shard, shard_address = loop.start_shard(settings)
    try:
        _, client = make_router(None, registry_redis_url=url, registry_prefix=prefix)
        # The shard announces itself and the router reads the registry in the background: wait for both.
        shards = wait_until(
            lambda: [s for s in loop.run(client.list_shards()).shards if s.healthy],
            what="the registered shard to be discovered",
        )
        assert [(s.city, s.address, s.healthy) for s in shards] == [("milan", shard_address, True)]
        assert shards[0].bbox.min_lat < CENTRES["milan"][0] < shards[0].bbox.max_lat
        response = loop.run(client.search(router_request(unit_rows(np.random.default_rng(13), 1), 2)))
        assert list(response.coverage.answered) == ["milan"]
    finally:
        loop.run(shard.stop(0))


def test_a_late_shard_is_reported_within_the_request_deadline(loop, cluster, make_router):
    async def stall(request):
        await asyncio.sleep(3)

    late, late_address = loop.start_shard(
        ShardSettings(verify_model=False, store_root=cluster["root"], city="milan", watch_interval_s=0, grace_s=0),
        before_search=stall,
    )
    try:
        router, client = make_router(
            {"milan": [late_address], "turin": [cluster["shards"]["turin"][1]]},
            cache_memory_entries=0,
            request_deadline_s=0.4,
            shard_deadline_s=0.3,
        )
        from tests.support.cluster import health_status

        assert health_status(f"127.0.0.1:{router.port}") == 1
        partial_before = _metric("vpr_router_partial_results_total")
        started = time.perf_counter()
        response = loop.run(client.search(router_request(unit_rows(np.random.default_rng(14), 2), 4)))
        assert time.perf_counter() - started < 1.5
        assert list(response.coverage.answered) == ["turin"]
        assert [(f.city, f.address) for f in response.coverage.failed] == [("milan", late_address)]
        assert response.coverage.failed[0].reason.startswith("DEADLINE_EXCEEDED")
        assert all(len(hits.hits) == 4 for hits in response.results)
        assert _metric("vpr_router_partial_results_total") == partial_before + 1
    finally:
        loop.run(late.stop(0))


def test_cluster_searcher_batches_and_retries_what_a_late_shard_missed(loop, cluster, make_router):
    """Evaluations ask again for a batch some city missed (vpr.search.until_complete), 16 queries a request."""
    from types import SimpleNamespace

    from vpr.cluster.remote import ROUTER_BATCH, ClusterSearcher
    from vpr.search import SearchOptions

    calls = []

    async def late_twice(request):
        calls.append(request.queries.count)
        if len(calls) <= 2:
            await asyncio.sleep(0.6)

    late, late_address = loop.start_shard(
        ShardSettings(verify_model=False, store_root=cluster["root"], city="milan", watch_interval_s=0, grace_s=0),
        before_search=late_twice,
    )
    try:
        router, _ = make_router(
            {"milan": [late_address]}, cache_memory_entries=0, request_deadline_s=0.5, shard_deadline_s=0.4
        )
        address = f"127.0.0.1:{router.port}"
        queries = unit_rows(np.random.default_rng(15), ROUTER_BATCH + 4)
        embedder = SimpleNamespace(model_id=MODEL_ID)  # descriptors are given: only their model id is needed
        impatient = ClusterSearcher(address, embedder)
        assert [len(p) for p in impatient.search_descriptors(queries[:4], SearchOptions(k=3))] == [0, 0, 0, 0]
        assert impatient.incomplete_queries == 4  # the late city's answer is missing: counted, not hidden
        patient = ClusterSearcher(address, embedder, retry_delays_s=(0.1, 0.1, 0.1))
        results = patient.search_descriptors(queries, SearchOptions(k=3))
        assert patient.incomplete_queries == 0 and all(len(p) == 3 for p in results)
        assert calls[-2:] == [ROUTER_BATCH, 4]  # the second call was retried, then both batches answered
    finally:
        loop.run(late.stop(0))
