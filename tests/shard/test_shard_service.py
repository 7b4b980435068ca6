"""The shard service over real gRPC on ephemeral ports: search, refusals, lazy load, idle unload, reload, health."""

from __future__ import annotations

import asyncio
import json
import uuid

import grpc
import numpy as np
import pytest
import redis
from prometheus_client import REGISTRY

from services.shard.config import ShardSettings
from services.shard.server import create_server
from tests.support.cluster import MODEL_ID, health_status, publish, random_city, wait_until
from vpr.cluster.clients import ShardClient
from vpr.errors import ModelMismatchError
from vpr.gallery.index import search_table_bytes
from vpr.gallery.store import GalleryStore
from vpr.v1 import shard_pb2, shard_pb2_grpc
from vpr.wire import descriptors_to_proto

SERVING, NOT_SERVING = 1, 2


class FakeClock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def store(tmp_path):
    return GalleryStore(tmp_path / "store")


@pytest.fixture
def turin(store):
    rng = np.random.default_rng(7)
    descriptors, lat, lng = random_city(rng, "turin", 300)
    version = publish(store, "turin", descriptors, lat, lng)
    return descriptors, lat, lng, version


@pytest.fixture
def start_shard(loop, store):
    started = []

    def start(*, clock=None, before_search=None, **overrides):
        fields = {"city": "turin", "watch_interval_s": 0, "grace_s": 0, **overrides}
        settings = ShardSettings(store_root=store.root, **{"verify_model": False, **fields})
        seams = {name: value for name, value in (("clock", clock), ("before_search", before_search)) if value}

        async def make():
            shard = create_server(settings, **seams)
            port = shard.port
            await shard.start()
            return shard, ShardClient(f"127.0.0.1:{port}", timeout_s=5)

        shard, client = loop.run(make())
        started.append((shard, client))
        return shard, client

    yield start
    for shard, client in started:
        loop.run(client.close())
        loop.run(shard.stop(0))


def search_request(queries, k=5, model_id=MODEL_ID, circle=None, precision=5):
    request = shard_pb2.ShardSearchRequest(queries=descriptors_to_proto(queries, model_id), k=k, precision=precision)
    if circle:
        request.circle.lat, request.circle.lng, request.circle.radius_m = circle
    return request


def test_search_matches_the_library_and_carries_metadata(loop, store, turin, start_shard):
    descriptors, lat, lng, version = turin
    shard, client = start_shard()
    queries = descriptors[:3] + 0.01
    response = loop.run(client.search(search_request(queries, k=4)))
    assert (response.city, response.gallery_version, response.model_id) == ("turin", version, MODEL_ID)
    expected = store.open("turin").search(queries, 4, MODEL_ID)
    assert len(response.results) == 3
    for hits, want in zip(response.results, expected):
        assert [h.distance for h in hits.hits] == pytest.approx([d for d, _ in want], abs=1e-6)
        assert [h.item.key for h in hits.hits] == [f"a{p}_0" for _, p in want]
        assert all(h.gallery_version == version and h.item.city == "turin" for h in hits.hits)
    assert response.results[0].hits[0].item.pano_id == "a0"


def test_circle_limits_hits_to_the_radius(loop, turin, start_shard):
    descriptors, lat, lng, _ = turin
    _, client = start_shard()
    from vpr.geo import haversine_m

    centre = (float(lat[0]), float(lng[0]))
    response = loop.run(client.search(search_request(descriptors[:2], k=50, circle=(*centre, 600.0))))
    inside = haversine_m(*centre, lat, lng) <= 600.0
    for hits in response.results:
        assert 0 < len(hits.hits) <= inside.sum()
        assert all(haversine_m(*centre, h.item.lat, h.item.lng) <= 600.0 for h in hits.hits)


def test_refusals_name_the_field(loop, turin, start_shard):
    descriptors = turin[0]
    _, client = start_shard()
    with pytest.raises(grpc.aio.AioRpcError) as refused:
        loop.run(client.search(search_request(descriptors[:1], model_id="other-model")))
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "model_id" in refused.value.details()
    assert "other-model" in refused.value.details() and MODEL_ID in refused.value.details()
    for request, field in (
        (search_request(descriptors[:1], k=0), "'k'"),
        (search_request(descriptors[:1], precision=9), "precision"),
        (search_request(descriptors[:1, :8]), "dim"),
    ):
        with pytest.raises(grpc.aio.AioRpcError) as refused:
            loop.run(client.search(request))
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert field in refused.value.details()


def test_lazy_load_and_idle_unload_follow_the_injected_clock(loop, turin, start_shard):
    clock = FakeClock()
    shard, client = start_shard(eager_load=False, idle_unload_s=60, clock=clock)
    address = f"127.0.0.1:{shard.port}"
    info = loop.run(client.info())
    assert not info.loaded and info.memory_bytes == 0 and info.count == 300 and info.model_id == MODEL_ID
    assert health_status(address) == SERVING  # lazy: serving once the manifest is validated
    loop.run(client.search(search_request(turin[0][:1])))
    info = loop.run(client.info())
    assert info.loaded and info.memory_bytes > 0
    assert REGISTRY.get_sample_value("vpr_shard_index_loaded", {"city": "turin"}) == 1
    assert REGISTRY.get_sample_value("vpr_shard_index_items", {"city": "turin"}) == 300
    clock.now += 59
    assert not shard.servicer.check_idle()
    clock.now += 2
    assert shard.servicer.check_idle()
    assert not loop.run(client.info()).loaded
    assert REGISTRY.get_sample_value("vpr_shard_index_loaded", {"city": "turin"}) == 0
    response = loop.run(client.search(search_request(turin[0][:1], k=1)))  # loads again on demand
    assert response.results[0].hits[0].item.key == "a0_0"
    assert loop.run(client.info()).loaded


def test_reload_swaps_versions_without_failing_a_search_in_flight(loop, store, turin, start_shard):
    descriptors, lat, lng, first = turin
    release = asyncio.Event()
    entered = asyncio.Event()

    async def hold(request):
        if request.k == 7:  # only the search this test holds
            entered.set()
            await release.wait()

    settings = ShardSettings(verify_model=False, store_root=store.root, city="turin", watch_interval_s=0, grace_s=0)

    async def scenario():
        shard = create_server(settings, before_search=hold)
        port = shard.port
        await shard.start()
        client = ShardClient(f"127.0.0.1:{port}", timeout_s=5)
        try:
            held = asyncio.ensure_future(client.search(search_request(descriptors[:2], k=7)))
            await entered.wait()
            second = await asyncio.to_thread(
                publish, store, "turin", descriptors[::-1].copy(), lat[::-1], lng[::-1], tag="b"
            )
            assert (await client.info()).gallery_version == first  # no watcher: still the old version
            info = await client.reload()
            assert (info.gallery_version, info.loaded) == (second, True)
            release.set()
            # The held search started before the swap: it finishes (on whichever version it got) without error.
            assert len((await held).results) == 2
            after = await client.search(search_request(descriptors[:1], k=1))
            assert after.gallery_version == second and after.results[0].hits[0].gallery_version == second
            assert after.results[0].hits[0].item.key == "b299_0"
            pinned = await client.reload(first)
            assert pinned.gallery_version == first
            with pytest.raises(grpc.aio.AioRpcError) as missing:
                await client.reload("v000099")
            assert missing.value.code() == grpc.StatusCode.NOT_FOUND and "v000001" in missing.value.details()
            assert (await client.info()).gallery_version == first  # a failed reload keeps serving
        finally:
            await client.close()
            await shard.stop(0)

    loop.run(scenario())


def test_a_swap_moves_the_ivf_pq_search_table_to_the_new_version(loop, store, start_shard):
    descriptors, lat, lng = random_city(np.random.default_rng(8), "turin", 2000)
    publish(store, "turin", descriptors, lat, lng, index_type="ivf-pq")
    shard, client = start_shard()
    old = shard.servicer.gallery
    assert search_table_bytes(old.index) > 0
    second = publish(store, "turin", descriptors[::-1].copy(), lat[::-1], lng[::-1], tag="b", index_type="ivf-pq")
    assert loop.run(client.reload()).gallery_version == second
    new = shard.servicer.gallery
    assert new.version == second and search_table_bytes(new.index) > 0 and search_table_bytes(old.index) == 0
    found = loop.run(client.search(search_request(descriptors[:3], k=1)))
    assert [result.hits[0].item.key for result in found.results] == ["b1999_0", "b1998_0", "b1997_0"]


def test_watcher_follows_the_current_pointer(loop, store, turin, start_shard):
    descriptors, lat, lng, first = turin
    shard, client = start_shard(eager_load=False)
    second = publish(store, "turin", descriptors[:50], lat[:50], lng[:50], tag="c")
    assert loop.run(shard.servicer.check_current())
    info = loop.run(client.info())
    assert (info.gallery_version, info.count, info.loaded) == (second, 50, False)
    store.rollback("turin", first)
    assert loop.run(shard.servicer.check_current())
    assert loop.run(client.search(search_request(descriptors[:1]))).gallery_version == first


def test_health_waits_for_a_gallery_then_drains(loop, store, start_shard):
    prefix = f"vpr:test:{uuid.uuid4().hex[:8]}:"
    shard, client = start_shard(
        city="milan", watch_interval_s=0.02, registry_redis_url="redis://127.0.0.1:6379/0", registry_prefix=prefix
    )
    address = f"127.0.0.1:{shard.port}"
    registry = redis.Redis.from_url("redis://127.0.0.1:6379/0")
    assert health_status(address) == NOT_SERVING
    assert not registry.exists(f"{prefix}milan:{address}")  # routers learn of a shard only once it can serve
    # (ShardClient's channel is health-checked and soon refuses a replica not SERVING; a plain one asks the servicer.)
    with grpc.insecure_channel(address) as channel:
        with pytest.raises(grpc.RpcError) as missing:
            shard_pb2_grpc.ShardStub(channel).Info(shard_pb2.ShardInfoRequest(), timeout=2)
    assert missing.value.code() == grpc.StatusCode.NOT_FOUND and "milan" in missing.value.details()
    descriptors, lat, lng = random_city(np.random.default_rng(1), "milan", 20)
    version = publish(store, "milan", descriptors, lat, lng)
    wait_until(lambda: health_status(address) == SERVING, 5, what="milan serving")
    wait_until(lambda: registry.exists(f"{prefix}milan:{address}"), 5, what="registration once serving")
    assert loop.run(client.info()).gallery_version == version
    loop.run(shard.stop(0))
    assert health_status(address) is None  # stopped: nothing answers any more
    assert not registry.exists(f"{prefix}milan:{address}")
    registry.close()


def test_registers_in_redis_with_a_ttl_and_deregisters_on_stop(loop, turin, start_shard):
    prefix = f"vpr:test:{uuid.uuid4().hex[:8]}:"
    shard, _ = start_shard(registry_redis_url="redis://127.0.0.1:6379/0", registry_prefix=prefix, registry_ttl_s=5)
    client = redis.Redis.from_url("redis://127.0.0.1:6379/0")
    key = f"{prefix}turin:127.0.0.1:{shard.port}"
    wait_until(lambda: client.exists(key), 5, what="registration")
    assert json.loads(client.get(key)) == {"city": "turin", "address": f"127.0.0.1:{shard.port}"}
    assert 0 < client.pttl(key) <= 5000
    loop.run(shard.stop(0))
    assert not client.exists(key)
    client.close()


def test_a_failed_preparation_stops_saying_preparing(loop, turin, start_shard):
    """The gallery's descriptors are not the shard's model's (MODEL_ID is made up), so extracting its local
    features fails: Info then reports no preparation, and `vpr eval --rerank` does not wait for one."""
    shard, client = start_shard(rerank_prepare=True)
    shard.servicer.wait_local_features(timeout_s=120)
    info = loop.run(client.info())
    assert info.count == 300 and not info.local_features_preparing and info.local_features_ready == 0


def test_a_shard_whose_descriptor_spec_makes_another_model_id_refuses_to_start(loop, store, turin):
    """The gallery holds synthetic descriptors; a shard whose spec is Lite0 at 64 px names both ids and stops."""
    settings = ShardSettings(
        store_root=store.root,
        city="turin",
        watch_interval_s=0,
        grace_s=0,
        input_long_side=64,
        long_sides="",
        engine="torch",
    )

    async def start():
        shard = create_server(settings)
        try:
            await shard.start()
        finally:
            await shard.stop(0)

    with pytest.raises(ModelMismatchError) as refused:
        loop.run(start(), timeout=120)
    message = str(refused.value)
    assert MODEL_ID in message and "lite0-gem" in message and "VPR_MODEL" in message


@pytest.mark.parametrize("threads", [1, 3])
def test_every_search_thread_runs_faiss_on_the_configured_openmp_threads(loop, turin, start_shard, threads):
    """OpenMP's thread count belongs to the calling thread, so the main thread's setting never reaches the
    search threads; left alone, each search would take every core on top of the other searches."""
    import faiss

    shard, client = start_shard(faiss_threads=threads, search_threads=2)
    executor = shard.servicer._executor
    seen = {executor.submit(faiss.omp_get_max_threads).result() for _ in range(8)}
    assert seen == {threads}
    assert loop.run(client.search(search_request(turin[0][:1]))).results[0].hits
