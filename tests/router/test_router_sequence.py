"""Sequence search through the cluster: real gRPC shards search their city's order, the router merges each
frame's lists by sequence score, and the answer equals the library's own search over the same store.

Each city is a route of places whose descriptors are random unit vectors, published with a `seq` column
in a shuffled build order; the drive is Turin's route at 2× the gallery's spacing, with noise.
"""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from services.router.config import RouterSettings
from services.router.server import create_server as create_router
from services.shard.config import ShardSettings
from tests.support.cluster import CENTRES, DIM, MODEL_ID, unit_rows
from vpr.cluster.channels import error_field
from vpr.cluster.clients import RouterClient
from vpr.cluster.requests import search_request
from vpr.gallery.store import GalleryStore
from vpr.search import SearchOptions, merge_sequence_hits, sequence_search_city
from vpr.sequence import SequenceOptions
from vpr.v1 import common_pb2
from vpr.wire import predictions_from_hits

PLACES = 120


def publish_route(store: GalleryStore, city: str, vectors: np.ndarray, seed: int) -> None:
    lat0, lng0 = CENTRES[city]
    items = [
        {
            "key": f"{city}{place}",
            "path": f"/synthetic/{city}/{place:04d}.jpg",
            "lat": lat0 + place * 1e-4,
            "lng": lng0,
            "city": city,
            "pano_id": f"{city}{place}",
            "crop_index": 0,
            "seq": int(place),
        }
        for place in range(PLACES)
    ]
    order = np.random.default_rng(seed).permutation(PLACES)
    store.publish(city, [items[i] for i in order], vectors[order], MODEL_ID, "flat")


@pytest.fixture(scope="module")
def routes(loop, tmp_path_factory):
    root = tmp_path_factory.mktemp("sequence-store")
    store = GalleryStore(root)
    rng = np.random.default_rng(11)
    vectors = {city: unit_rows(rng, PLACES) for city in ("turin", "milan")}
    for seed, (city, rows) in enumerate(vectors.items()):
        publish_route(store, city, rows, seed)
    shards = {
        city: loop.start_shard(
            ShardSettings(verify_model=False, store_root=root, city=city, watch_interval_s=0, grace_s=0)
        )
        for city in vectors
    }

    async def start():
        import json

        shards_file = root.parent / "sequence-shards.json"
        layout = [{"city": city, "addresses": [address]} for city, (_, address) in shards.items()]
        shards_file.write_text(json.dumps({"shards": layout}))
        router = create_router(RouterSettings(shards_file=shards_file, grace_s=0, cache_memory_entries=0))
        await router.start()
        return router, RouterClient(f"127.0.0.1:{router.port}", timeout_s=10)

    router, client = loop.run(start())
    yield {"store": store, "vectors": vectors, "client": client}
    loop.run(client.close())
    loop.run(router.stop(0))
    for shard, _ in shards.values():
        loop.run(shard.stop(0))


def drive(vectors: np.ndarray, speed: float, frames: int, noise: float = 0.45, seed: int = 3):
    truth = np.floor(4 + speed * np.arange(frames) + 0.5).astype(int)
    rows = vectors[truth] + noise * np.random.default_rng(seed).normal(size=(frames, DIM))
    return (rows / np.linalg.norm(rows, axis=1, keepdims=True)).astype(np.float32), truth


def test_the_router_merges_each_frame_by_sequence_score_as_the_library_does(loop, routes):
    frames, truth = drive(routes["vectors"]["turin"], 2.0, 40)
    options, sequence = SearchOptions(k=4), SequenceOptions(length=10)
    request = search_request(frames, MODEL_ID, options, sequence=sequence)
    response = loop.run(routes["client"].search(request))
    assert sorted(response.coverage.answered) == ["milan", "turin"]
    assert len(response.results) == len(frames)
    store = routes["store"]
    per_city = [
        sequence_search_city(store.open(city), frames, MODEL_ID, options, sequence) for city in ("milan", "turin")
    ]
    for f, result in enumerate(response.results):
        expected = merge_sequence_hits([city[f] for city in per_city], options.k)
        got = list(result.hits)
        assert [h.item.key for h in got] == [h.gallery.items.item(h.position)["key"] for h in expected]
        assert all(h.sequenced for h in got)
        assert [h.sequence_score for h in got] == pytest.approx([h.sequence_score for h in expected], abs=1e-5)
    # The drive is Turin's: past the first window, its frames land on their places.
    top = [predictions_from_hits(list(r.hits))[0] for r in response.results]
    right = [p.city == "turin" and abs(int(p.item_key[5:]) - t) <= 1 for p, t in zip(top[9:], truth[9:])]
    assert np.mean(right) >= 0.95
    assert all(p.sequence_score is not None for p in top)


def test_a_frame_list_is_not_the_single_frame_answer(loop, routes):
    """The router asked the shards for sequences: single-frame top-1s differ on this noisy drive."""
    frames, _ = drive(routes["vectors"]["turin"], 1.0, 30, noise=0.5)
    single = loop.run(routes["client"].search(search_request(frames, MODEL_ID, SearchOptions(k=1))))
    sequence = loop.run(
        routes["client"].search(search_request(frames, MODEL_ID, SearchOptions(k=1), sequence=SequenceOptions()))
    )
    assert not any(h.sequenced for r in single.results for h in r.hits)
    differ = [a.hits[0].item.key != b.hits[0].item.key for a, b in zip(single.results, sequence.results)]
    assert sum(differ) >= 3


@pytest.mark.parametrize(
    "sequence, fields, field",
    [
        (common_pb2.SequenceRequest(length=0, min_speed=0.5, max_speed=2), {}, "sequence_length"),
        (common_pb2.SequenceRequest(length=10, min_speed=2, max_speed=0.5), {}, "min_speed"),
        (common_pb2.SequenceRequest(length=10, min_speed=0, max_speed=2), {}, "min_speed"),
        (common_pb2.SequenceRequest(length=10, min_speed=0.5, max_speed=2), {"vote_groups": 2}, "vote_groups"),
    ],
)
def test_bad_sequences_are_refused_naming_the_field(loop, routes, sequence, fields, field):
    frames, _ = drive(routes["vectors"]["turin"], 1.0, 6)
    request = search_request(frames, MODEL_ID, SearchOptions(k=3))
    request.sequence.CopyFrom(sequence)
    for name, value in fields.items():
        setattr(request, name, value)
    with pytest.raises(grpc.aio.AioRpcError) as caught:
        loop.run(routes["client"].search(request))
    assert caught.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert error_field(caught.value) == field


def test_the_cache_keeps_sequences_apart_from_single_frames_and_each_other():
    from services.router.cache import cache_key

    frames, _ = drive(unit_rows(np.random.default_rng(0), PLACES), 1.0, 5)
    single = search_request(frames, MODEL_ID, SearchOptions(k=3))
    keys = {
        cache_key(single),
        cache_key(search_request(frames, MODEL_ID, SearchOptions(k=3), sequence=SequenceOptions(length=10))),
        cache_key(search_request(frames, MODEL_ID, SearchOptions(k=3), sequence=SequenceOptions(length=5))),
        cache_key(search_request(frames, MODEL_ID, SearchOptions(k=3), sequence=SequenceOptions(max_speed=1.5))),
    }
    assert len(keys) == 4
