"""Re-ranking served by the cluster: the embedder extracts the query's local features, each shard verifies
its own top candidates against the gallery's cached local features, the router merges by fused score,
the gateway exposes it as rerank=on. Runs on the real session cluster of tests/conftest.py.

The reference is the library's local path (vpr.search.LocalSearcher with the same model): the cluster
must give the same predictions, inliers and scores.
"""

from __future__ import annotations

import io

import grpc
import numpy as np
import pytest
from PIL import Image

from tests.support.gateway import CLUSTER_LONG_SIDES


@pytest.fixture(scope="module")
def apis(gateway_cluster):
    from vpr.api import VPR
    from vpr.cluster.remote import RemoteEmbedder
    from vpr.embedding import Embedder
    from vpr.models import load_model

    remote = RemoteEmbedder(gateway_cluster.embedder_addr)
    cluster = VPR(gateway_cluster.store_root, embedder=remote, router=gateway_cluster.router_addr, progress=False)
    local = VPR(
        gateway_cluster.store_root,
        embedder=Embedder(load_model(input_long_side=64), CLUSTER_LONG_SIDES),
        progress=False,
    )
    yield cluster, local
    remote.close()


def turin_shard_settings(store_root, **fields):
    """A turin shard of the session cluster's descriptor spec (so that it re-ranks with the same model)."""
    from services.shard.config import ShardSettings

    return ShardSettings(
        store_root=store_root,
        city="turin",
        watch_interval_s=0,
        grace_s=0,
        input_long_side=64,
        long_sides=CLUSTER_LONG_SIDES,
        rerank_prepare=True,
        **fields,
    )


def _query(gateway_cluster, city: str = "turin", index: int = 5) -> np.ndarray:
    """A gallery image, cropped and shifted a little: the same place seen slightly differently."""
    _, path = gateway_cluster.items[city][index]
    pixels = np.asarray(Image.open(path).convert("RGB"))
    return np.ascontiguousarray(pixels[6:, 9:])


def test_cluster_rerank_equals_the_local_path(gateway_cluster, apis):
    cluster, local = apis
    queries = [_query(gateway_cluster, "turin", 5), _query(gateway_cluster, "milan", 2)]
    served = cluster.search(queries, k=4, rerank=True, rerank_k=6)
    reference = local.search(queries, k=4, rerank=True, rerank_k=6)
    for got, want in zip(served, reference):
        assert [p.item_key for p in got] == [p.item_key for p in want]
        assert [p.inliers for p in got] == [p.inliers for p in want]
        np.testing.assert_allclose([p.rerank_score for p in got], [p.rerank_score for p in want], atol=1e-3)
        assert [p.confidence for p in got] == [p.confidence for p in want]
    # Both cities were searched and merged by score: each query's own place is its top-1, clearly verified.
    for predictions, (city, index) in zip(served, [("turin", 5), ("milan", 2)]):
        assert predictions[0].item_key == gateway_cluster.items[city][index][0]["key"]
        scores = [p.rerank_score for p in predictions]
        assert scores == sorted(scores, reverse=True)
        assert predictions[0].inliers > predictions[1].inliers
        assert predictions[0].confidence > 50


def test_many_reranked_queries_go_to_the_shards_in_slices_and_come_back_in_order(gateway_cluster, apis):
    """9 re-ranked queries reach each shard as slices of 4, 4 and 1 (services.router.fanout.query_slices),
    asked concurrently; the answers are the local path's, query by query."""
    from services.router.fanout import RERANK_QUERIES_PER_CALL, query_slices
    from vpr.cluster.requests import search_request
    from vpr.search import SearchOptions

    cluster, local = apis
    places = [("turin", i) for i in range(5)] + [("milan", i) for i in range(4)]
    queries = [_query(gateway_cluster, city, index) for city, index in places]
    descriptors, features = cluster.embedder.embed_with_local_features(queries)
    request = search_request(descriptors, cluster.embedder.model_id, SearchOptions(k=3, rerank_k=6), features)
    from vpr.v1 import shard_pb2

    parts = query_slices(shard_pb2.ShardSearchRequest(queries=request.queries, k=3, rerank=request.rerank))
    assert [p.queries.count for p in parts] == [4, 4, 1] == [len(p.rerank.queries.features) for p in parts]
    assert RERANK_QUERIES_PER_CALL == 4 and b"".join(p.queries.data for p in parts) == request.queries.data
    served = cluster.search(queries, k=3, rerank=True, rerank_k=6)
    reference = local.search(queries, k=3, rerank=True, rerank_k=6)
    assert [[p.item_key for p in got] for got in served] == [[p.item_key for p in want] for want in reference]
    assert [got[0].item_key for got in served] == [gateway_cluster.items[c][i][0]["key"] for c, i in places]


def test_a_re_ranked_sequence_is_verified_in_the_shards_as_the_library_does(gateway_cluster, apis):
    """Six frames, more than a slice of re-ranked queries: a sequence reaches each shard whole, every frame
    verified there, and the answers and sequence scores are the local path's."""
    from vpr.sequence import SequenceOptions

    cluster, local = apis
    frames = [_query(gateway_cluster, "turin", i) for i in range(6)]
    sequence = SequenceOptions(length=4)
    served = cluster.search(frames, k=3, cities=["turin"], sequence=sequence, rerank=True, rerank_k=6)
    reference = local.search(frames, k=3, cities=["turin"], sequence=sequence, rerank=True, rerank_k=6)
    plain = local.search(frames, k=3, cities=["turin"], sequence=sequence)
    for got, want in zip(served, reference):
        assert [p.item_key for p in got] == [p.item_key for p in want]
        np.testing.assert_allclose([p.sequence_score for p in got], [p.sequence_score for p in want], atol=1e-3)
    assert [p[0].item_key for p in served] == [gateway_cluster.items["turin"][i][0]["key"] for i in range(6)]
    moved = [abs(a.sequence_score - b.sequence_score) for p, q in zip(served, plain) for a, b in zip(p, q)]
    assert max(moved) > 1e-3  # the verification weighed in


def test_gateway_sequence_with_rerank_on(gw):
    user = gw.user()
    shots = [gw.query_image("turin", i) for i in (2, 3, 4, 5)]
    response = gw.search(
        user, [data for data, _ in shots], num_predictions=3, sequence="true", sequence_length=4, rerank="on"
    )
    assert response.status_code == 200, response.text
    for entry, (_, item) in zip(response.json()["results"], shots):
        assert entry["predictions"][0]["item_key"] == item["key"]
        scores = [p["sequence_score"] for p in entry["predictions"]]
        assert None not in scores and scores == sorted(scores, reverse=True)
        # Ranked by their lines, not by verification: no per-prediction verification to claim either way.
        assert entry["verification"] is None
        assert all(p["verified"] is None and p["rerank_score"] is None for p in entry["predictions"])


def test_rerank_changes_the_order_only_through_verification(gateway_cluster, apis):
    """Without re-ranking the same search is ordered by distance and carries no scores."""
    cluster, _ = apis
    [plain] = cluster.search([_query(gateway_cluster)], k=4)
    assert all(p.rerank_score is None and p.inliers is None for p in plain)
    distances = [p.distance for p in plain]
    assert distances == sorted(distances)


def test_gallery_local_features_are_cached_beside_the_city(gateway_cluster, apis):
    cluster, _ = apis
    cluster.search([_query(gateway_cluster)], k=3, rerank=True, rerank_k=5, cities=["turin"])
    cached = list((gateway_cluster.store_root / "turin" / "local-features").rglob("*.npz"))
    assert len(cached) >= 5


def test_shards_report_their_prepared_local_features_and_evaluations_wait_for_them(gateway_cluster):
    """Info (through the router's ListShards) says how many of the served items have local features cached;
    `vpr eval --rerank` through a cluster waits until every preparing replica has all of them."""
    from vpr.cluster.remote import _city_shards, wait_for_local_features

    seen = []
    assert wait_for_local_features(gateway_cluster.router_addr, "turin", timeout_s=60, progress=seen.append)
    [status] = _city_shards(gateway_cluster.router_addr, "turin")
    assert status.local_features_preparing and status.count == len(gateway_cluster.items["turin"])
    assert status.local_features_ready == status.count and sum(seen) == status.count


def test_shard_refuses_local_features_of_other_settings(gateway_cluster, apis):
    from vpr.cluster.clients import RouterClient
    from vpr.cluster.requests import search_request
    from vpr.search import QueryLocalFeatures, SearchOptions

    cluster, _ = apis
    descriptors, local = cluster.embedder.embed_with_local_features([_query(gateway_cluster)])
    wrong = QueryLocalFeatures(local.features, "b10-320-all-int8-000000000000")
    request = search_request(descriptors, cluster.embedder.model_id, SearchOptions(k=3, rerank_k=5), wrong)

    async def call():
        async with RouterClient(gateway_cluster.router_addr, timeout_s=10) as router:
            return await router.search(request)

    with pytest.raises(grpc.RpcError) as raised:
        gateway_cluster.loop.run(call())
    assert raised.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "local_features" in raised.value.details() and "000000000000" in raised.value.details()

    request.rerank.queries.features.append(request.rerank.queries.features[0])  # two feature sets, one query
    with pytest.raises(grpc.RpcError) as raised:
        gateway_cluster.loop.run(call())
    assert raised.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "2 local feature sets for 1 queries" in raised.value.details()


def test_gateway_rerank_on(gw):
    user = gw.user()
    image, item = gw.query_image("turin", 3)
    pixels = np.asarray(Image.open(io.BytesIO(image)).convert("RGB"))[5:, 7:]
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels)).save(buffer, "JPEG", quality=92)
    response = gw.search(user, [buffer.getvalue()], num_predictions=3, rerank="on")
    assert response.status_code == 200, response.text
    [entry] = response.json()["results"]
    predictions = entry["predictions"]
    assert predictions[0]["item_key"] == item["key"]
    assert all(p["inliers"] is not None and p["rerank_score"] is not None and p["verified"] for p in predictions)
    assert entry["verification"] == {"verified": 3, "unverified": 0}
    assert [p["rerank_score"] for p in predictions] == sorted((p["rerank_score"] for p in predictions), reverse=True)
    [entry_off] = gw.search(user, [buffer.getvalue()], num_predictions=3, rerank="off").json()["results"]
    assert all(p["inliers"] is None and p["verified"] is None for p in entry_off["predictions"])
    assert entry_off["verification"] is None


def test_eval_through_the_gateway_matches_the_cluster_path(gateway_cluster, apis, gw, tmp_path):
    """`vpr eval --gateway`: the same ranks as the gRPC path, from the gateway's re-ranked answers."""
    from vpr.datasets import ImageRecord
    from vpr.sdk import Client

    cluster, _ = apis
    records = []
    for index in (1, 4, 6):
        item, _ = gateway_cluster.items["turin"][index]
        path = tmp_path / f"q{index}.jpg"
        Image.fromarray(_query(gateway_cluster, "turin", index)).save(path, quality=92)
        records.append(ImageRecord(path=str(path), lat=item["lat"], lng=item["lng"], city="turin"))
    user = gw.user()
    with Client("http://testserver", user.key, http_client=gw.client) as client:
        through_gateway = cluster.evaluate(
            records, city="turin", k=5, rerank=True, gateway=client, out_dir=tmp_path / "report"
        )
    direct = cluster.evaluate(records, city="turin", k=5, rerank=True)
    assert through_gateway["settings"]["through"] == "gateway" and direct["settings"]["through"] == "cluster"
    assert [q["first_positive_rank"] for q in through_gateway["per_query"]] == [1, 1, 1]
    assert [q["ranked"] for q in through_gateway["per_query"]] == [q["ranked"] for q in direct["per_query"]]
    assert through_gateway["model_id"] == gateway_cluster.model_id
    assert (tmp_path / "report" / "report.json").is_file() and (tmp_path / "report" / "recall.png").is_file()


def test_a_shard_still_preparing_answers_at_once_unverified_and_those_follow_the_verified(
    gateway_cluster, apis, tmp_path
):
    """A fresh turin shard whose gallery features are not prepared yet (its preparation waits behind other
    work) answers a re-ranked search at once in global order, each hit unverified, instead of extracting on
    the search path past the deadline. Beside milan's verified hits, the query's answer is then the global ranking, each prediction saying whether it was verified;
    once prepared, the same search is verified and ordered by score."""
    import json
    import shutil
    import threading

    from services.router.config import RouterSettings

    cluster, _ = apis
    fresh = tmp_path / "store"
    shutil.copytree(gateway_cluster.store_root / "turin", fresh / "turin", ignore=shutil.ignore_patterns("local-*"))
    loop = gateway_cluster.loop
    turin, turin_address = loop.start_shard(turin_shard_settings(fresh, eager_load=False))
    gate = threading.Event()
    turin.servicer._prepare_pool.submit(gate.wait, 60)  # the one preparation thread is busy elsewhere
    loop.run(turin.servicer.ensure_loaded(), timeout=120)  # loaded (its preparation queued), as after a start
    milan_address = next(s.address for s in loop.run(_list_shards(gateway_cluster.router_addr)) if s.city == "milan")
    shards_file = tmp_path / "shards.json"
    layout = {"turin": [turin_address], "milan": [milan_address]}
    shards_file.write_text(json.dumps({"shards": [{"city": c, "addresses": a} for c, a in layout.items()]}))
    router, router_address = loop.start_router(
        RouterSettings(shards_file=shards_file, grace_s=0, cache_memory_entries=0)
    )
    try:
        from vpr.api import VPR

        mixed = VPR(fresh, embedder=cluster.embedder, router=router_address, progress=False)
        query = [_query(gateway_cluster, "turin", 5)]
        [predictions] = mixed.search(query, k=10, rerank=True, rerank_k=6)
        assert not list((fresh / "turin" / "local-features").rglob("*.npz"))  # nothing extracted on the way
        assert {p.city for p in predictions} == {"turin", "milan"}
        assert [p.distance for p in predictions] == sorted(p.distance for p in predictions)
        assert all(p.verified is False and p.inliers is None for p in predictions if p.city == "turin")
        assert all(p.verified and p.inliers is not None for p in predictions if p.city == "milan")
        assert predictions[0].item_key == gateway_cluster.items["turin"][5][0]["key"]
        # A re-ranked sequence meanwhile is the plain one: its frames stay unverified, nothing is extracted.
        from vpr.sequence import SequenceOptions

        frames = [_query(gateway_cluster, "turin", i) for i in range(4)]
        sequence = SequenceOptions(length=4)
        waiting = mixed.search(frames, k=3, cities=["turin"], sequence=sequence, rerank=True, rerank_k=6)
        unverified = mixed.search(frames, k=3, cities=["turin"], sequence=sequence)
        assert [[(p.item_key, p.sequence_score) for p in row] for row in waiting] == [
            [(p.item_key, p.sequence_score) for p in row] for row in unverified
        ]
        assert not list((fresh / "turin" / "local-features").rglob("*.npz"))

        gate.set()
        turin.servicer.wait_local_features(timeout_s=120)
        [prepared] = mixed.search(query, k=10, rerank=True, rerank_k=6)
        assert all(p.verified for p in prepared)
        assert [p.rerank_score for p in prepared] == sorted((p.rerank_score for p in prepared), reverse=True)
        assert prepared[0].item_key == gateway_cluster.items["turin"][5][0]["key"]
        [plain] = mixed.search(query, k=3)
        assert all(p.verified is None for p in plain)
    finally:
        gate.set()
        loop.run(router.stop(0))
        loop.run(turin.stop(0))


async def _list_shards(router_address: str):
    from vpr.cluster.clients import RouterClient

    async with RouterClient(router_address, timeout_s=10) as router:
        return (await router.list_shards()).shards


def test_a_shard_set_to_compact_local_features_verifies_compact_queries_and_refuses_full_ones(gateway_cluster, apis):
    """local_features = "compact" (the [descriptor] setting every tier shares): the shard keeps the gallery's
    features in the compact format (vpr.rerank.COMPACT_SETTINGS' fields), much smaller than the full ones
    beside them, verifies queries whose features an extractor of the same format made, and refuses the full
    format's, naming both."""
    from vpr.cluster.clients import ShardClient
    from vpr.cluster.requests import search_request
    from vpr.rerank import LocalFeatureExtractor, settings_for
    from vpr.search import QueryLocalFeatures, SearchOptions
    from vpr.v1 import shard_pb2

    cluster, local = apis
    shard, address = gateway_cluster.loop.start_shard(
        turin_shard_settings(gateway_cluster.store_root, local_features="compact")
    )
    try:
        shard.servicer.wait_local_features(timeout_s=120)
        compact = LocalFeatureExtractor(local.embedder, settings_for(CLUSTER_LONG_SIDES, "compact"))
        full_id = LocalFeatureExtractor(local.embedder).settings_id
        assert compact.settings_id != full_id and compact.settings.storage == "binary"
        folders = {f.name: f for f in (gateway_cluster.store_root / "turin" / "local-features").iterdir()}
        sizes = {
            name: sum(p.stat().st_size for p in folders[name].rglob("*.npz")) / len(gateway_cluster.items["turin"])
            for name in (compact.settings_id, full_id)
        }
        assert sizes[compact.settings_id] < 0.5 * sizes[full_id]

        query = _query(gateway_cluster, "turin", 5)
        descriptors, features = compact.embed_with_local_features([query])
        features = QueryLocalFeatures(features, compact.settings_id)
        request = search_request(descriptors, cluster.embedder.model_id, SearchOptions(k=3, rerank_k=6), features)

        async def search(rerank):
            client = ShardClient(address, timeout_s=30)  # made in the loop, as grpc.aio wants
            try:
                return await client.search(shard_pb2.ShardSearchRequest(queries=request.queries, k=3, rerank=rerank))
            finally:
                await client.close()

        def call(rerank):
            return gateway_cluster.loop.run(search(rerank))

        [hits] = call(request.rerank).results
        assert hits.hits[0].item.key == gateway_cluster.items["turin"][5][0]["key"]
        assert all(hit.reranked for hit in hits.hits) and hits.hits[0].inliers > hits.hits[1].inliers

        _, full = cluster.embedder.embed_with_local_features([query])
        wrong = search_request(descriptors, cluster.embedder.model_id, SearchOptions(k=3, rerank_k=6), full)
        with pytest.raises(grpc.RpcError) as raised:
            call(wrong.rerank)
        assert raised.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert full_id in raised.value.details() and compact.settings_id in raised.value.details()
    finally:
        gateway_cluster.loop.run(shard.stop(0))
