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
        # The tests compare answers, not latency: a 70-frame sequence takes a shard most of the default
        # 1 s deadline on this loop (both shards share it), and a loaded machine would drop a city.
        settings = RouterSettings(
            shards_file=shards_file, grace_s=0, cache_memory_entries=0, shard_deadline_s=20, request_deadline_s=30
        )
        router = create_router(settings)
        await router.start()
        return router, RouterClient(f"127.0.0.1:{router.port}", timeout_s=30)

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


def test_a_sequences_deadlines_grow_with_its_frames():
    from vpr.cluster.requests import RERANK_SECONDS_PER_QUERY, SEQUENCE_SECONDS_PER_FRAME, deadline_s

    rows = unit_rows(np.random.default_rng(0), 50)
    single = search_request(rows, MODEL_ID, SearchOptions(k=3))
    sequence = search_request(rows, MODEL_ID, SearchOptions(k=3), sequence=SequenceOptions())
    assert deadline_s(2.0, single) == 2.0
    assert deadline_s(2.0, sequence) == pytest.approx(2.0 + 50 * SEQUENCE_SECONDS_PER_FRAME)
    sequence.rerank.k = 20  # a re-ranked sequence gets both allowances
    assert deadline_s(2.0, sequence) == pytest.approx(
        2.0 + 50 * (SEQUENCE_SECONDS_PER_FRAME + RERANK_SECONDS_PER_QUERY)
    )


def test_a_request_past_the_message_limit_is_refused_before_it_is_sent():
    from vpr.cluster.requests import check_request_size
    from vpr.errors import InputError

    request = search_request(unit_rows(np.random.default_rng(0), 50), MODEL_ID, SearchOptions(k=3))
    check_request_size(request, limit=request.ByteSize())
    with pytest.raises(InputError) as caught:
        check_request_size(request, limit=request.ByteSize() - 1)
    assert caught.value.field == "files" and "50 images" in caught.value.message
    assert "rerank=off" not in caught.value.message
    request.rerank.k = 20
    with pytest.raises(InputError) as caught:
        check_request_size(request, limit=100)
    assert "local features" in caught.value.message and "rerank=off" in caught.value.message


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


# ---- online: SearchFrame, one frame at a time under a sequence id ----------------------------------------


def frame_request(sequence_id: str, index: int, row: np.ndarray, sequence=None, k: int = 3):
    from vpr.v1 import router_pb2

    search = search_request(row[None, :], MODEL_ID, SearchOptions(k=k), sequence=sequence or SequenceOptions())
    return router_pb2.SequenceFrameRequest(sequence_id=sequence_id, frame=index, search=search)


def test_frames_sent_one_at_a_time_get_the_batch_answer(loop, routes):
    """The router holds the last HELD_FRAMES frames: for a shorter sequence, all its answers rest on."""
    frames, _ = drive(routes["vectors"]["turin"], 1.0, 70, seed=8)
    batch = loop.run(
        routes["client"].search(search_request(frames, MODEL_ID, SearchOptions(k=3), sequence=SequenceOptions()))
    )
    assert sorted(batch.coverage.answered) == ["milan", "turin"]
    for index, row in enumerate(frames):
        answer = loop.run(routes["client"].search_frame(frame_request("drive-a", index, row)))
        assert answer.frame == index and answer.frames_used == index + 1
        assert [h.item.key for h in answer.hits.hits] == [h.item.key for h in batch.results[index].hits]
        assert [h.sequence_score for h in answer.hits.hits] == pytest.approx(
            [h.sequence_score for h in batch.results[index].hits], abs=1e-5
        )
        assert sorted(answer.coverage.answered) == ["milan", "turin"]


def test_sequences_are_kept_apart_and_a_resent_frame_is_idempotent(loop, routes):
    turin, _ = drive(routes["vectors"]["turin"], 1.0, 12, noise=0.2, seed=9)
    milan, _ = drive(routes["vectors"]["milan"], 1.0, 12, noise=0.2, seed=10)
    for index in range(12):
        a = loop.run(routes["client"].search_frame(frame_request("turin-1", index, turin[index])))
        b = loop.run(routes["client"].search_frame(frame_request("milan-1", index, milan[index])))
        assert a.hits.hits[0].item.city == "turin" and b.hits.hits[0].item.city == "milan"
    again = loop.run(routes["client"].search_frame(frame_request("turin-1", 11, turin[11])))
    assert again.frames_used == 12 and again.hits.hits[0].item.key == a.hits.hits[0].item.key
    # A frame whose predecessors this router never saw is answered on what it holds, and says so.
    late = loop.run(routes["client"].search_frame(frame_request("turin-2", 30, turin[5])))
    assert late.frames_used == 1


@pytest.mark.parametrize(
    "sequence_id, change, field",
    [
        ("has space", None, "sequence_id"),
        ("", None, "sequence_id"),
        ("x" * 129, None, "sequence_id"),
        ("same-id", "length", "sequence_id"),  # options changed mid-sequence
        ("no-sequence", "drop", "sequence"),
        ("two-rows", "rows", "queries"),
        ("re-ranked", "rerank", "rerank"),  # online frames are not verified
    ],
)
def test_bad_frames_are_refused_naming_the_field(loop, routes, sequence_id, change, field):
    frames, _ = drive(routes["vectors"]["turin"], 1.0, 2, seed=12)
    if change == "length":
        loop.run(routes["client"].search_frame(frame_request(sequence_id, 0, frames[0])))
    request = frame_request(
        sequence_id, 1, frames[1], sequence=SequenceOptions(length=5) if change == "length" else None
    )
    if change == "drop":
        request.search.ClearField("sequence")
    if change == "rows":
        request.search.CopyFrom(search_request(frames, MODEL_ID, SearchOptions(k=3), sequence=SequenceOptions()))
    if change == "rerank":
        request.search.rerank.CopyFrom(common_pb2.RerankRequest(k=20))
    with pytest.raises(grpc.aio.AioRpcError) as caught:
        loop.run(routes["client"].search_frame(request))
    assert caught.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert error_field(caught.value) == field


def test_the_router_forgets_the_least_recent_and_idle_sequences():
    from services.router.sequences import SequenceFrames

    now = [0.0]
    held = SequenceFrames(max_sequences=2, idle_s=10.0, clock=lambda: now[0])
    rows = unit_rows(np.random.default_rng(1), 3)
    for name in ("a", "b", "c"):
        held.add(frame_request(name, 0, rows[0]))
    assert len(held) == 2  # "a" went first
    assert len(held.add(frame_request("a", 1, rows[1]))) == 1  # a new sequence: frame 0 is gone
    now[0] = 11.0
    held.add(frame_request("d", 0, rows[2]))
    assert len(held) == 1  # the others idled out


def test_online_frames_keep_their_thumbnails_and_the_window_gets_them_in_order():
    """Raw pixels online (vpr.pixels): each frame's thumbnail is held beside its descriptor and the
    window's are joined in frame order; one frame without a thumbnail leaves the window without pixels.
    Thumbnails differ per frame, so they are not part of the options every frame must repeat."""
    from services.router.sequences import SequenceFrames

    held = SequenceFrames()
    rows = unit_rows(np.random.default_rng(2), 4)
    thumbs = [bytes([frame]) * 2048 for frame in range(4)]
    for frame in range(3):
        request = frame_request("cam", frame, rows[frame])
        request.search.sequence.thumbnails = thumbs[frame]
        count = len(held.add(request))
        assert held.thumbnails(request, count) == b"".join(thumbs[: frame + 1])
    bare = frame_request("cam", 3, rows[3])  # same options, no thumbnail
    assert held.thumbnails(bare, len(held.add(bare))) == b""
