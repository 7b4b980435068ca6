"""A city split into partitions, one real shard each (real gRPC): the router's merge equals a search of the
whole city, a query never sees two versions of it while its partitions swap one by one, and a missing or
failed partition shows in the coverage."""

from __future__ import annotations

import json
import time

import faiss
import grpc
import numpy as np
import pytest
from prometheus_client import REGISTRY

from services.router.config import RouterSettings
from services.router.partitions import common_version
from services.shard.config import ShardSettings
from tests.support.cluster import (
    DIM,
    MODEL_ID,
    QueryStream,
    publish,
    random_city,
    router_request,
    unit_rows,
    wait_until,
)
from vpr.cluster.clients import RouterClient, ShardClient
from vpr.cluster.requests import search_request
from vpr.gallery.store import GalleryStore
from vpr.geo import haversine_m
from vpr.search import SearchOptions
from vpr.sequence import SequenceOptions
from vpr.v1 import common_pb2, shard_pb2

PARTITIONS = 3
FAST = {"info_refresh_s": 0.05, "registry_refresh_s": 0.1, "reconnect_backoff_max_s": 0.2, "grace_s": 0}


@pytest.fixture
def city(tmp_path):
    """milan, 600 items in 3 partitions, and its rows for ground truth."""
    store = GalleryStore(tmp_path / "store", segment_rows=64)
    descriptors, lat, lng = random_city(np.random.default_rng(7), "milan", 600, spread_m=3000)
    publish(store, "milan", descriptors, lat, lng, partitions=PARTITIONS)
    return {"store": store, "descriptors": descriptors, "lat": lat, "lng": lng}


@pytest.fixture
def start(loop, tmp_path):
    """start("shard", partition=..., **settings) or start("router", [addresses], **settings)."""
    started = []

    def make(kind, *args, **fields):
        if kind == "shard":
            settings = ShardSettings(
                verify_model=False, store_root=tmp_path / "store", city="milan", grace_s=0, **fields
            )
            shard, address = loop.start_shard(settings)
            started.append(("shard", shard, None))
            return shard, address
        shards_file = tmp_path / f"shards-{len(started)}.json"
        shards_file.write_text(json.dumps({"shards": [{"city": "milan", "addresses": args[0]}]}))
        router, _ = loop.start_router(RouterSettings(shards_file=shards_file, **{**FAST, **fields}))
        client = loop.run(_in_loop(RouterClient, f"127.0.0.1:{router.port}", timeout_s=5))
        started.append(("router", router, client))
        return router, client

    yield make
    for kind, server, client in reversed(started):
        if client is not None:
            loop.run(client.close())
        loop.run(server.stop(0))


def _keys(hits: common_pb2.HitList) -> list[str]:
    return [hit.item.key for hit in hits.hits]


def _exact(city, queries, k, circle=None):
    """Ground truth: faiss over the whole city's rows (the radius by haversine_m)."""
    index = faiss.IndexFlatL2(DIM)
    index.add(city["descriptors"])
    params = None
    if circle is not None:
        inside = haversine_m(circle[0], circle[1], city["lat"], city["lng"]) <= circle[2]
        params = faiss.SearchParameters(sel=faiss.IDSelectorBatch(np.flatnonzero(inside).astype(np.int64)))
    distances, positions = index.search(queries, k, params=params)
    return [[(float(d), int(p)) for d, p in zip(ds, ps) if p >= 0] for ds, ps in zip(distances, positions)]


def _wait_for_partitions(loop, client, count):
    wait_until(
        lambda: sum(s.partitions == PARTITIONS for s in loop.run(client.list_shards()).shards) == count,
        10,
        what="the router knowing every partition",
    )


def test_a_split_city_answers_exactly_as_the_whole_city(loop, city, start):
    addresses = [start("shard", partition=p, watch_interval_s=0)[1] for p in range(PARTITIONS)]
    _, client = start("router", addresses, cache_memory_entries=0)
    _wait_for_partitions(loop, client, PARTITIONS)
    shards = loop.run(client.list_shards()).shards
    assert sorted(s.partition for s in shards) == list(range(PARTITIONS))
    assert sum(s.count for s in shards) == 600 and min(s.count for s in shards) > 150  # CRC-32 spreads them
    queries = np.concatenate([city["descriptors"][:4], unit_rows(np.random.default_rng(8), 4)])
    centre = (float(city["lat"][0]), float(city["lng"][0]), 800.0)
    for circle in (None, centre):
        response = loop.run(client.search(router_request(queries, 10, circle=circle)))
        assert list(response.coverage.answered) == ["milan"] and not response.coverage.failed
        assert dict(response.gallery_versions) == {"milan": "v000001"}
        # the per-city counters exist from the first search, at 0, so rate() sees their first event
        for counter in ("vpr_router_hedges_total", "vpr_router_failovers_total", "vpr_router_shard_failures_total"):
            assert REGISTRY.get_sample_value(counter, {"city": "milan"}) is not None
        for hits, truth in zip(response.results, _exact(city, queries, 10, circle)):
            assert _keys(hits) == [f"a{p}_0" for _, p in truth]
            assert np.allclose([hit.distance for hit in hits.hits], [d for d, _ in truth], atol=1e-5)


def test_a_query_never_sees_two_versions_while_the_partitions_swap(loop, city, start):
    """Partition 2's shard does not watch the store: after a publish the others hold both versions, and the
    router keeps asking every partition for the old one until partition 2 has loaded the new one."""
    watching = [start("shard", partition=p, watch_interval_s=0.05, previous_grace_s=0.5)[1] for p in range(2)]
    lagging, lagging_address = start("shard", partition=2, watch_interval_s=0)
    _, client = start("router", [*watching, lagging_address], cache_memory_entries=0)
    _wait_for_partitions(loop, client, PARTITIONS)
    rng = np.random.default_rng(9)
    requests = [router_request(unit_rows(rng, 3), 8) for _ in range(4)]
    with QueryStream(loop, client, requests) as stream:
        stream.wait_for(lambda r: dict(r.gallery_versions) == {"milan": "v000001"}, what="answers of v000001")
        new = publish(city["store"], "milan", *random_city(rng, "milan", 450, spread_m=3000), tag="b", partitions=3)
        wait_until(
            lambda: sum(len(s.held_versions) == 2 for s in _shard_infos(loop, watching)) == 2,
            10,
            what="the watching partitions holding both versions",
        )
        stream.wait_for(lambda r: dict(r.gallery_versions) == {"milan": "v000001"}, what="v000001 while one lags")
        loop.run(_reload(lagging_address))
        stream.wait_for(lambda r: dict(r.gallery_versions) == {"milan": new}, what="answers of the new version")
        wait_until(
            lambda: all(list(s.held_versions) == [new] for s in _shard_infos(loop, watching)),
            10,
            what="the old version dropped after the grace",
        )
        # the swap can be over in fewer answers on a slow machine: keep asking until the count says enough
        wait_until(lambda: len(stream.answers) > 20, 30, what="more than 20 answers through the swap")
    assert not stream.errors, stream.errors[:3]
    assert len(stream.answers) > 20
    for _, response in stream.answers:
        assert not response.coverage.failed
        (version,) = dict(response.gallery_versions).values()
        tag = "a" if version == "v000001" else "b"
        for hits in response.results:
            assert {hit.gallery_version for hit in hits.hits} == {version}
            assert all(key.startswith(tag) for key in _keys(hits)) and len(hits.hits) == 8


async def _in_loop(make, *args, **kwargs):
    """grpc.aio clients belong to the loop that made them: make them in the test loop's thread."""
    return make(*args, **kwargs)


async def _reload(address):
    client = ShardClient(address)
    try:
        return await client.reload()
    finally:
        await client.close()


def _shard_infos(loop, addresses):
    async def infos():
        clients = [ShardClient(address) for address in addresses]
        try:
            return [await client.info() for client in clients]
        finally:
            for client in clients:
                await client.close()

    return loop.run(infos())


def test_a_missing_or_failed_partition_shows_in_the_coverage(loop, city, start):
    shards = [start("shard", partition=p, watch_interval_s=0) for p in range(PARTITIONS)]
    _, partial = start("router", [address for _, address in shards[:2]], cache_memory_entries=0)
    _wait_for_partitions(loop, partial, 2)
    query = router_request(city["descriptors"][:1], 5)
    response = loop.run(partial.search(query))
    assert not response.coverage.answered and not response.results[0].hits
    assert [f.reason for f in response.coverage.failed] == ["no shard serves partition 2 of the 3 of milan"]

    _, client = start("router", [address for _, address in shards], cache_memory_entries=0, shard_deadline_s=0.5)
    _wait_for_partitions(loop, client, PARTITIONS)
    loop.run(shards[1][0].stop(0))
    response = loop.run(client.search(query))
    assert not response.coverage.answered
    (failure,) = response.coverage.failed
    assert failure.city == "milan" and failure.reason.startswith("milan partition 1/3: ")
    assert response.results[0].hits  # the other partitions' hits still come back, marked incomplete


def test_a_sequence_is_refused_on_a_split_city(loop, city, start):
    addresses = [start("shard", partition=p, watch_interval_s=0)[1] for p in range(PARTITIONS)]
    _, client = start("router", addresses, cache_memory_entries=0)
    _wait_for_partitions(loop, client, PARTITIONS)
    request = search_request(city["descriptors"][:3], MODEL_ID, SearchOptions(k=5), sequence=SequenceOptions(length=3))
    with pytest.raises(grpc.aio.AioRpcError) as refused:
        loop.run(client.search(request))
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "milan is split into partitions" in refused.value.details()


def test_a_shard_without_a_fitting_partition_setting_refuses_to_start(loop, city, tmp_path):
    for partition, expected in ((None, "set VPR_SHARD_PARTITION"), (3, "partition must be 0 to 2, not 3")):
        settings = ShardSettings(
            verify_model=False, store_root=tmp_path / "store", city="milan", partition=partition, grace_s=0
        )
        with pytest.raises(Exception, match=expected):
            loop.start_shard(settings)


def test_the_cache_answers_a_split_city_only_for_the_version_its_partitions_hold(loop, city, start):
    addresses = [start("shard", partition=p, watch_interval_s=0.05, previous_grace_s=0)[1] for p in range(3)]
    _, client = start("router", addresses)
    _wait_for_partitions(loop, client, PARTITIONS)
    request = router_request(city["descriptors"][:2], 5)
    first = loop.run(client.search(request))
    assert not first.cached and loop.run(client.search(request)).cached
    new = publish(city["store"], "milan", *random_city(np.random.default_rng(3), "milan", 300), tag="c", partitions=3)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # cached answers of the old version, until every partition holds the new
        response = loop.run(client.search(request))
        if dict(response.gallery_versions) != {"milan": "v000001"}:
            break
        assert all(key.startswith("a") for key in _keys(response.results[0]))
    assert dict(response.gallery_versions) == {"milan": new} and not response.cached
    assert all(key.startswith("c") for key in _keys(response.results[0]))
    assert loop.run(client.search(request)).cached


def _info(served, *held):
    return shard_pb2.ShardInfo(gallery_version=served, held_versions=[served, *held])


def test_the_version_asked_is_the_newest_every_partition_holds():
    # a publish under way: partition 0 swapped (keeping v1), partition 1 not yet
    assert common_version([[_info("v000002", "v000001")], [_info("v000001")]]) == "v000001"
    # both swapped: the new one, though both still hold the old one
    assert common_version([[_info("v000002", "v000001")], [_info("v000002", "v000001")]]) == "v000002"
    # a rollback: both serve v1 again and still hold v2; the version served wins over the newer name
    assert common_version([[_info("v000001", "v000002")], [_info("v000001", "v000002")]]) == "v000001"
    # one replica of partition 1 swapped, another not: any replica holding it will do
    assert common_version([[_info("v000002")], [_info("v000001"), _info("v000002", "v000001")]]) == "v000002"
    assert common_version([[_info("v000003")], [_info("v000001")]]) is None


class _Clock:
    now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_a_partition_nobody_searches_lets_its_previous_version_go(loop, city, tmp_path):
    clock = _Clock()
    settings = ShardSettings(verify_model=False, store_root=tmp_path / "store", city="milan", partition=0, grace_s=0)
    shard, address = loop.start_shard(settings.model_copy(update={"watch_interval_s": 0}), clock=clock)
    try:
        new = publish(
            city["store"], "milan", *random_city(np.random.default_rng(4), "milan", 300), tag="e", partitions=3
        )
        assert list(loop.run(_reload(address)).held_versions) == [new, "v000001"]
        clock.now += 299
        assert not shard.servicer.check_previous()
        clock.now += 2  # previous_max_s (300 s) after the swap, though no search asked for the new version
        assert shard.servicer.check_previous()
        assert list(_shard_infos(loop, [address])[0].held_versions) == [new]
    finally:
        loop.run(shard.stop(0))
