"""Sequence search (vpr.sequence, vpr.sequence_gallery): the difference matrix, contrast enhancement, the
line search over speeds, the online protocol, and galleries ordered by `seq` or by their build order.

The galleries here are published into a real store with descriptors made to follow a route: each place
a random unit vector, each query frame its place's vector plus noise strong enough that a single frame
is often wrong, so only the sequence can be right.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from vpr.errors import InputError
from vpr.gallery.store import GalleryStore
from vpr.search import SearchOptions
from vpr.sequence import (
    MISSING,
    DenseCosts,
    SequenceOptions,
    SparseCosts,
    contrast_enhance,
    dense_costs,
    line_costs,
    search_frames,
    verification_bonus,
)
from vpr.sequence_gallery import Verified, gallery_order, place_distances, sequence_city

MODEL = "test-model-32"
DIM = 32


def unit(rows: np.ndarray) -> np.ndarray:
    return (rows / np.linalg.norm(rows, axis=1, keepdims=True)).astype(np.float32)


def route(places: int, seed: int = 0) -> np.ndarray:
    return unit(np.random.default_rng(seed).normal(size=(places, DIM)))


def frames_along(places_vectors: np.ndarray, truth: np.ndarray, noise: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return unit(places_vectors[truth] + noise * rng.normal(size=(len(truth), DIM)))


def truth_at(speed: float, frames: int, start: float = 3.0) -> np.ndarray:
    return np.floor(start + speed * np.arange(frames) + 0.5).astype(np.int64)


def difference_matrix(frames: np.ndarray, places: np.ndarray) -> np.ndarray:
    return ((frames[:, None, :] - places[None, :, :]) ** 2).sum(axis=2)


def accuracy(results, truth, tolerance: int = 1) -> float:
    return float(np.mean([abs(int(r.places[0]) - int(t)) <= tolerance for r, t in zip(results, truth)]))


# ---- options ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"length": 0}, "sequence_length"),
        ({"length": 101}, "sequence_length"),
        ({"length": 2.5}, "sequence_length"),
        ({"min_speed": 0.0}, "min_speed"),
        ({"max_speed": float("nan")}, "max_speed"),
        ({"max_speed": 11.0}, "max_speed"),
        ({"min_speed": 1.5, "max_speed": 1.0}, "min_speed"),
        ({"contrast_radius": 0}, "contrast_radius"),
        ({"candidates": 0}, "sequence_candidates"),
        ({"full_matrix_max_places": -1}, "full_matrix_max_places"),
        ({"speed_memory": -1}, "speed_memory"),
        ({"speed_prior": -0.5}, "speed_prior"),
        ({"speed_prior": float("inf")}, "speed_prior"),
        ({"place_contrast": 1}, "place_contrast"),
    ],
)
def test_options_name_the_bad_field(kwargs, field):
    with pytest.raises(InputError) as caught:
        SequenceOptions(**kwargs)
    assert caught.value.field == field


def test_speeds_span_the_range_with_far_ends_at_most_one_place_apart():
    options = SequenceOptions(length=10, min_speed=0.5, max_speed=2.0)
    speeds = options.speeds
    assert speeds[0] == 0.5 and speeds[-1] == 2.0
    # The longest window (20 frames: the slow window at 0.5×) sets the sampling.
    assert options.max_window == 20 and np.diff(speeds).max() * (options.max_window - 1) <= 1.0 + 1e-9
    assert list(SequenceOptions(length=1).speeds) == [0.5]  # one frame: speed is moot


# ---- contrast enhancement ----------------------------------------------------------------------


def test_contrast_enhancement_is_the_local_z_score_of_each_row():
    d = np.random.default_rng(3).random((4, 30))
    radius = 3
    out = contrast_enhance(d, radius)
    for t in range(4):
        for p in range(30):
            window = d[t, max(0, p - radius) : p + radius + 1]
            assert out[t, p] == pytest.approx((d[t, p] - window.mean()) / window.std(), abs=1e-4)
    whole = contrast_enhance(d, None)
    assert np.allclose(whole, (d - d.mean(1, keepdims=True)) / d.std(1, keepdims=True), atol=1e-5)


def test_a_flat_window_enhances_to_the_mean_not_to_infinity():
    out = contrast_enhance(np.ones((2, 8)), 2)
    assert np.isfinite(out).all() and (out == 0).all()


# ---- line search ---------------------------------------------------------------------------------


@pytest.mark.parametrize("speed", [0.5, 1.0, 2.0])
def test_the_line_search_follows_non_unit_speeds(speed):
    places = route(140)
    truth = truth_at(speed, 60)
    frames = frames_along(places, truth, noise=0.45)
    enhanced = contrast_enhance(difference_matrix(frames, places), None)
    single = search_frames(DenseCosts(enhanced), 1, SequenceOptions(length=1))
    results = search_frames(DenseCosts(enhanced), 1, SequenceOptions(length=10))
    later = slice(9, None)  # frames with a full window
    assert accuracy(single[later], truth[later]) < 0.5  # the noise defeats single frames ...
    assert accuracy(results[later], truth[later]) >= 0.95  # ... and the sequence recovers them
    found = np.array([r.speeds[0] for r in results[later]])
    assert np.median(np.abs(found - speed)) <= 0.15 * speed


def test_the_diagonal_alone_loses_a_double_speed_drive():
    """The reason for the speed range: a unit-speed search cannot follow a drive at 2×."""
    places = route(140)
    truth = truth_at(2.0, 60)
    enhanced = contrast_enhance(difference_matrix(frames_along(places, truth, noise=0.45), places), None)
    diagonal = search_frames(DenseCosts(enhanced), 1, SequenceOptions(length=10, min_speed=1.0, max_speed=1.0))
    ranged = search_frames(DenseCosts(enhanced), 1, SequenceOptions(length=10))
    assert accuracy(diagonal[9:], truth[9:]) < accuracy(ranged[9:], truth[9:]) - 0.3


def test_a_slow_drive_gets_a_window_of_as_many_places_as_a_unit_speed_one():
    """At 0.5× a window of 10 frames crosses only 5 places; the slow window crosses 10 (20 frames) once the
    speed memory knows the drive is slow, so it sees as much of the street as the 1× search does."""
    options = SequenceOptions(length=10)
    assert options.max_window == 20 and options.window(None) == 10
    assert options.window(np.log(0.5)) == 20 and options.window(np.log(0.8)) == 13
    assert options.window(np.log(1.5)) == 10 and options.window(np.log(0.2)) == 20  # never past length / min_speed
    assert SequenceOptions(length=10, slow_window=False).window(np.log(0.5)) == 10
    places = route(140)
    truth = truth_at(0.5, 120)
    enhanced = contrast_enhance(difference_matrix(frames_along(places, truth, noise=0.65), places), None)
    slow = search_frames(DenseCosts(enhanced), 1, options)
    frames = search_frames(DenseCosts(enhanced), 1, SequenceOptions(length=10, slow_window=False))
    later = slice(19, None)
    assert accuracy(slow[later], truth[later]) >= 0.98
    assert accuracy(frames[later], truth[later]) <= accuracy(slow[later], truth[later]) - 0.05


def test_the_speed_memory_follows_a_drive_that_speeds_up():
    """The prior pulls towards the speed of the lines before; a drive going from 1× to 2× is still
    followed once the memory has seen the new speed, and without memory the options are the prior-free
    search."""
    places = route(200)
    truth = np.concatenate([truth_at(1.0, 50), truth_at(2.0, 50, start=53.0)])
    enhanced = contrast_enhance(difference_matrix(frames_along(places, truth, noise=0.45), places), None)
    remembering = search_frames(DenseCosts(enhanced), 1, SequenceOptions(length=10))
    assert accuracy(remembering[9:50], truth[9:50]) >= 0.95
    assert accuracy(remembering[75:], truth[75:]) >= 0.95  # 25 frames after the change
    found = np.array([r.speeds[0] for r in remembering[75:]])
    assert np.median(found) == pytest.approx(2.0, rel=0.1)
    # The memory also sizes a slow drive's window (slow_window), which no prior weight turns off.
    forgetting = search_frames(DenseCosts(enhanced), 3, SequenceOptions(length=10, speed_memory=0, slow_window=False))
    priorless = search_frames(DenseCosts(enhanced), 3, SequenceOptions(length=10, speed_prior=0.0, slow_window=False))
    for a, b in zip(forgetting, priorless):
        assert np.array_equal(a.places, b.places) and np.allclose(a.scores, b.scores)


def test_the_place_contrast_tames_hubs_that_are_near_every_frame():
    """A stretch of places near every frame (views alike and bland, as dark ones are to night frames)
    takes frames from the route without the place contrast, and loses them with it."""
    places = route(120)
    hub = unit(places.mean(axis=0, keepdims=True))
    rng = np.random.default_rng(9)
    gallery = places.copy()
    gallery[40:48] = unit(hub + 0.25 * rng.normal(size=(8, DIM)))  # the hubs: places 40-47
    truth = truth_at(1.0, 100, start=10.0)
    frames = unit(frames_along(places, truth, noise=0.5) + 0.5 * hub)
    d = difference_matrix(frames, gallery)
    plain = search_frames(dense_costs(d, SequenceOptions(place_contrast=False)), 1, SequenceOptions())
    tamed = search_frames(dense_costs(d, SequenceOptions()), 1, SequenceOptions())
    away = [t for t in range(9, 100) if not 36 <= truth[t] <= 52]  # frames whose place is no hub
    in_hubs = [sum(40 <= int(results[t].places[0]) < 48 for t in away) for results in (plain, tamed)]
    assert in_hubs[0] >= 8 and in_hubs[1] <= in_hubs[0] // 4, in_hubs  # 9 here since the slow window (10 before)
    right = [np.mean([abs(int(results[t].places[0]) - truth[t]) <= 1 for t in away]) for results in (plain, tamed)]
    assert right[1] >= right[0] + 0.15, right


def assert_prefixes_answer_alike(costs_of, frames: int, cuts, options=SequenceOptions()):
    """Online: the answers to the first `cut` frames are the same whether or not later frames exist.
    `costs_of(rows)` gives the costs of the first `rows` frames."""
    whole = search_frames(costs_of(frames), 3, options)
    for cut in cuts:
        prefix = search_frames(costs_of(cut), 3, options)
        for a, b in zip(prefix, whole[:cut]):
            assert np.array_equal(a.places, b.places) and np.allclose(a.scores, b.scores)


def test_the_place_contrast_is_online_too():
    places = route(60)
    frames = frames_along(places, truth_at(1.0, 30), noise=0.5)
    d = difference_matrix(frames, places)
    assert_prefixes_answer_alike(lambda rows: dense_costs(d[:rows], SequenceOptions()), len(d), (3, 8, 20))


def test_online_a_frame_sees_only_the_frames_up_to_it():
    places = route(80)
    truth = truth_at(1.0, 40)
    enhanced = contrast_enhance(difference_matrix(frames_along(places, truth, noise=0.5), places), None)
    assert_prefixes_answer_alike(
        lambda rows: DenseCosts(enhanced[:rows]), len(enhanced), (1, 5, 12, 25), SequenceOptions(length=10)
    )


def test_the_first_frame_is_its_own_single_frame_answer_and_early_frames_use_what_was_seen():
    places = route(50)
    truth = truth_at(1.0, 12)
    enhanced = contrast_enhance(difference_matrix(frames_along(places, truth, noise=0.3), places), None)
    options = SequenceOptions(length=10)
    results = search_frames(DenseCosts(enhanced), 5, options)
    assert list(results[0].places) == list(np.argsort(enhanced[0], kind="stable")[:5])
    # Frame 3's line has 4 cells: its cost is the mean of the enhanced cells along it.
    cost, speed, _ = line_costs(DenseCosts(enhanced), 3, np.array([truth[3]]), options)
    path = np.floor(truth[3] - speed[0] * np.arange(4) + 0.5).astype(int)
    assert cost[0] == pytest.approx(np.mean([enhanced[3 - k, path[k]] for k in range(4)]), abs=1e-5)
    assert results[3].scores[0] == pytest.approx(
        -line_costs(DenseCosts(enhanced), 3, results[3].places[:1], options)[0][0]
    )


def test_lines_off_the_gallery_count_only_their_cells_on_it():
    """A query that begins before the gallery's first place is still followed from where they meet."""
    places = route(60)
    truth = truth_at(1.0, 30, start=-6.0)  # the first 6 frames lie before the gallery
    frames = frames_along(places, np.clip(truth, 0, None), noise=0.2)
    enhanced = contrast_enhance(difference_matrix(frames, places), None)
    results = search_frames(DenseCosts(enhanced), 1, SequenceOptions(length=10))
    assert accuracy(results[12:], truth[12:]) == 1.0


def test_sparse_costs_never_prefer_a_place_the_index_did_not_return():
    costs = SparseCosts([np.array([4, 9, 4, 2])], [np.array([0.5, 0.7, 0.2, 0.9])], total_places=20)
    # Place 4 twice: its nearest crop (0.2) counts; every candidate sits at or below MISSING.
    values = costs.at(0, np.array([2, 4, 9, 5, -1, 25]))
    assert values[1] < values[0] < MISSING + 1e-6 and values[2] < values[0]
    assert values[3] == MISSING and np.isnan(values[4]) and np.isnan(values[5])
    [result] = search_frames(costs, 3, SequenceOptions(length=1))
    assert list(result.places) == [4, 9, 2]


def test_sparse_candidates_recover_the_route_like_the_full_matrix():
    places = route(300)
    truth = truth_at(1.5, 50)
    frames = frames_along(places, truth, noise=0.45)
    d = difference_matrix(frames, places)
    top = np.argsort(d, axis=1)[:, :40]
    sparse = SparseCosts(list(top), [d[t, top[t]] for t in range(len(d))], total_places=300)
    results = search_frames(sparse, 1, SequenceOptions(length=10))
    assert accuracy(results[9:], truth[9:]) >= 0.95


# ---- galleries --------------------------------------------------------------------------------


def publish_route(store: GalleryStore, city: str, vectors: np.ndarray, crops: int, order, with_seq: bool):
    """Place i of the route becomes panorama `pano{i}` with `crops` crops (the first crop is the place's
    vector, the others are noise), written in the build order `order`; `seq` = i when `with_seq`."""
    rng = np.random.default_rng(7)
    items, rows = [], []
    for place in order:
        for crop in range(crops):
            items.append(
                {
                    "key": f"pano{place}_{crop}",
                    "path": f"/data/pano{place}_{crop}.jpg",
                    "lat": 45.0 + place * 1e-4,
                    "lng": 7.6,
                    "pano_id": f"pano{place}",
                    "crop_index": crop,
                    "seq": int(place) * 10 if with_seq else None,  # gaps: only the order counts
                }
            )
            rows.append(vectors[place] if crop == 0 else unit(rng.normal(size=(1, DIM)))[0])
    store.publish(city, items, np.array(rows, np.float32), MODEL, "flat")
    return store.open(city)


def test_panorama_places_in_seq_order_are_the_min_over_their_crops(tmp_path):
    vectors = route(30)
    shuffled = np.random.default_rng(2).permutation(30)
    gallery = publish_route(GalleryStore(tmp_path), "turin", vectors, 3, shuffled, with_seq=True)
    order = gallery_order(gallery)
    assert order.places == 30 and order.ordered_by == "seq"
    pano = np.array([int(p[4:]) for p in gallery.items.column("pano_id").to_pylist()])
    assert np.array_equal(order.place_of, pano)  # place = the route index, whatever the build order
    queries = vectors[[4, 17]]
    distances = place_distances(gallery, queries, order)
    everything = difference_matrix(queries, gallery.descriptors(np.arange(len(gallery.items))))
    for place in (0, 4, 17, 29):
        members = np.flatnonzero(pano == place)
        assert np.allclose(distances[:, place], everything[:, members].min(axis=1), atol=1e-5)


def test_place_distances_take_the_minimum_across_chunk_boundaries(tmp_path, monkeypatch):
    """A panorama's crops split over two scan chunks still give the place its nearest crop."""
    import vpr.sequence_gallery as sequence_gallery

    monkeypatch.setattr(sequence_gallery, "MIN_CHUNK_ROWS", 7)
    monkeypatch.setattr(sequence_gallery, "DISTANCE_CELLS", 7)
    vectors = route(30)
    gallery = publish_route(GalleryStore(tmp_path), "turin", vectors, 3, np.arange(30), with_seq=True)
    order = gallery_order(gallery)
    queries = frames_along(vectors, np.array([2, 9, 25]), noise=0.3)
    distances = place_distances(gallery, queries, order)
    everything = difference_matrix(queries, gallery.descriptors(np.arange(len(gallery.items))))
    expected = np.stack([everything[:, order.place_of == p].min(axis=1) for p in range(30)], axis=1)
    assert np.allclose(distances, expected, atol=1e-5)


def test_without_seq_the_build_order_is_the_sequence(tmp_path):
    vectors = route(20)
    gallery = publish_route(GalleryStore(tmp_path), "turin", vectors, 2, np.arange(20)[::-1], with_seq=False)
    order = gallery_order(gallery)
    assert order.ordered_by == "build order"
    pano = np.array([int(p[4:]) for p in gallery.items.column("pano_id").to_pylist()])
    assert np.array_equal(order.place_of, 19 - pano)  # built last-first: place 0 is pano19


def test_a_gallery_with_some_items_unordered_is_refused_naming_seq(tmp_path):
    store = GalleryStore(tmp_path)
    items = [
        {"key": "a", "path": "/a.jpg", "lat": 45.0, "lng": 7.6, "seq": 1},
        {"key": "b", "path": "/b.jpg", "lat": 45.0, "lng": 7.6, "seq": None},
    ]
    store.publish("turin", items, route(2), MODEL, "flat")
    with pytest.raises(InputError) as caught:
        gallery_order(store.open("turin"))
    assert caught.value.field == "seq"


@pytest.mark.parametrize("cap", [10_000, 0])  # the full matrix, then top-K candidates from the index
@pytest.mark.parametrize("speed", [0.5, 2.0])
def test_sequence_city_follows_a_drive_through_a_shuffled_seq_gallery(tmp_path, cap, speed):
    vectors = route(150)
    gallery = publish_route(
        GalleryStore(tmp_path), "turin", vectors, 3, np.random.default_rng(5).permutation(150), with_seq=True
    )
    truth = truth_at(speed, 50)
    # Less noise than above: each place's two other crops are random vectors that its minimum also sees.
    frames = frames_along(vectors, truth, noise=0.35)
    sequence = SequenceOptions(length=10, full_matrix_max_places=cap, candidates=60)
    rows = sequence_city(gallery, frames, MODEL, 3, sequence)
    pano = [[int(gallery.items.item(h.position)["pano_id"][4:]) for h in row] for row in rows]
    correct = [abs(row[0] - t) <= 1 for row, t in zip(pano[9:], truth[9:])]
    assert np.mean(correct) >= 0.95
    for row, hits in zip(pano, rows):
        assert len(hits) == 3 and len(set(row)) == 3  # k distinct places per frame
        scores = [h.sequence_score for h in hits]
        assert scores == sorted(scores, reverse=True)
    # A place is answered by its crop nearest to the frame, at that crop's distance.
    panos = np.array([int(p[4:]) for p in gallery.items.column("pano_id").to_pylist()])
    for frame, (row, hits) in enumerate(zip(pano, rows)):
        for place, hit in zip(row, hits):
            crops = np.flatnonzero(panos == place)
            d = ((gallery.descriptors(crops) - frames[frame]) ** 2).sum(axis=1)
            assert hit.position == crops[np.argmin(d)] and hit.distance == pytest.approx(d.min(), abs=1e-4)


def test_sequence_city_keeps_predictions_inside_the_search_circle(tmp_path):
    vectors = route(60)
    gallery = publish_route(GalleryStore(tmp_path), "turin", vectors, 1, np.arange(60), with_seq=True)
    frames = frames_along(vectors, truth_at(1.0, 20), noise=0.3)
    # Places 0-20 lie within ~230 m of place 10 (1e-4 degrees of latitude apart, about 11 m).
    rows = sequence_city(gallery, frames, MODEL, 5, SequenceOptions(), geo=((45.0 + 10e-4, 7.6), 120.0))
    for row in rows:
        assert row and all(abs(gallery.items.item(h.position)["lat"] - (45.0 + 10e-4)) <= 120 / 111_000 for h in row)


def test_sequence_city_checks_the_model_and_the_frames(tmp_path):
    gallery = publish_route(GalleryStore(tmp_path), "turin", route(10), 1, np.arange(10), with_seq=True)
    with pytest.raises(InputError) as caught:
        sequence_city(gallery, np.zeros((3, DIM + 1), np.float32), MODEL, 3, SequenceOptions())
    assert caught.value.field == "descriptors"
    with pytest.raises(InputError) as caught:
        sequence_city(gallery, np.zeros((0, DIM), np.float32), MODEL, 3, SequenceOptions())
    assert caught.value.field == "frames"
    from vpr.errors import ModelMismatchError

    with pytest.raises(ModelMismatchError):
        sequence_city(gallery, np.zeros((3, DIM), np.float32), "other-model", 3, SequenceOptions())


def test_segments_written_before_the_seq_column_read_as_unordered(tmp_path):
    from vpr.gallery.items import SCHEMA_BEFORE_SEQ
    from vpr.gallery.segments import read_item_segment, sha256_file

    table = pa.Table.from_pylist([{"key": "a", "path": "/a.jpg", "lat": 45.0, "lng": 7.6}], schema=SCHEMA_BEFORE_SEQ)
    scratch = tmp_path / "old.arrow"
    with pa.ipc.new_file(str(scratch), table.schema) as writer:
        writer.write_table(table)
    path = tmp_path / f"{sha256_file(scratch)}.arrow"
    scratch.rename(path)
    read = read_item_segment(path, path.stat().st_size, 1)
    assert read["seq"].to_pylist() == [None] and read["key"].to_pylist() == ["a"]


def test_search_options_reject_voting_with_sequence(tmp_path):
    from vpr.search import check_sequence_options

    check_sequence_options(SearchOptions(rerank_k=20))  # re-ranking feeds the lines
    with pytest.raises(InputError) as caught:
        check_sequence_options(SearchOptions(ranking="voting"))
    assert caught.value.field == "ranking"


# ---- re-ranked sequences -----------------------------------------------------------------------


def test_the_verification_bonus_is_relative_to_the_frames_candidates():
    assert verification_bonus([40, 40, 40]).tolist() == [0.0, 0.0, 0.0]  # all alike: nothing moves
    assert verification_bonus([7]).tolist() == [0.0]
    bonus = verification_bonus([90, 30, 20, 30])
    assert bonus[0] > 1.5 and bonus[1:].tolist() == [0.0, 0.0, 0.0]
    # Scale-free: the same shape of inliers at a tenth of the counts moves the places alike.
    assert verification_bonus([9, 3, 2, 3]) == pytest.approx(bonus)


def verified_drive(gallery, frames, truth, rng, wrong_share: float) -> list:
    """Each frame's top 20 crops from the index, as a verification would score them: the true place's
    crop far above the rest, except in `wrong_share` of the frames, where a random wrong candidate is."""
    panos = np.array([int(p[4:]) for p in gallery.items.column("pano_id").to_pylist()])
    evidence = []
    for frame, row in enumerate(gallery.search(frames, 20, MODEL)):
        positions = np.array([p for _, p in row], np.int64)
        inliers = rng.integers(15, 30, len(positions))
        right = np.flatnonzero(np.abs(panos[positions] - truth[frame]) == 0)
        if rng.random() < wrong_share or not len(right):
            wrong = np.flatnonzero(np.abs(panos[positions] - truth[frame]) > 2)
            inliers[rng.choice(wrong)] = 120
        else:
            inliers[right] = 120
        evidence.append(Verified(positions, inliers))
    return evidence


@pytest.mark.parametrize("cap", [10_000, 0])  # the full matrix, then top-K candidates from the index
def test_verified_frames_pull_the_lines_to_the_places_they_single_out(tmp_path, cap):
    vectors = route(150)
    gallery = publish_route(GalleryStore(tmp_path), "turin", vectors, 1, np.arange(150), with_seq=True)
    truth = truth_at(1.0, 60)
    frames = frames_along(vectors, truth, noise=0.7)  # descriptors alone mostly lose the route at L = 5
    sequence = SequenceOptions(length=5, full_matrix_max_places=cap, candidates=60)
    evidence = verified_drive(gallery, frames, truth, np.random.default_rng(3), wrong_share=0.2)

    def r1(rows) -> float:
        top = [int(gallery.items.item(row[0].position)["pano_id"][4:]) for row in rows]
        return float(np.mean([abs(p - t) <= 1 for p, t in zip(top[4:], truth[4:])]))

    plain = r1(sequence_city(gallery, frames, MODEL, 1, sequence))
    verified = r1(sequence_city(gallery, frames, MODEL, 1, sequence, verified=evidence))
    # A fifth of the frames' verifications point elsewhere; the lines still follow the rest.
    assert verified >= 0.9 and verified >= plain + 0.3, (plain, verified)
    # Unverified frames (None) and a weight of 0 leave the plain search as it was.
    unverified = sequence_city(gallery, frames, MODEL, 1, sequence, verified=[None] * len(frames))
    assert r1(unverified) == plain
    weightless = SequenceOptions(length=5, full_matrix_max_places=cap, candidates=60, verification_weight=0)
    assert r1(sequence_city(gallery, frames, MODEL, 1, weightless, verified=evidence)) == plain
    with pytest.raises(InputError) as caught:
        sequence_city(gallery, frames, MODEL, 1, sequence, verified=evidence[:3])
    assert caught.value.field == "verified"


# ---- the manifest's order ----------------------------------------------------------------------


def test_manifests_give_records_their_order_from_seq_or_frame(tmp_path):
    from vpr.datasets import read_manifest

    (tmp_path / "frames.csv").write_text("path,lat,lng,frame\na.jpg,45,7,3\nb.jpg,45,7,1\n")
    (tmp_path / "both.csv").write_text("path,lat,lng,seq,frame\na.jpg,45,7,20,3\nb.jpg,45,7,,1\n")
    frames = read_manifest(tmp_path / "frames.csv")
    assert [r.seq for r in frames] == [3, 1] and frames[0].extra == {"frame": "3"}
    both = read_manifest(tmp_path / "both.csv")
    assert [r.seq for r in both] == [20, 1]  # seq first; a row without it falls back to its frame
    (tmp_path / "plain.csv").write_text("path,lat,lng\na.jpg,45,7\n")
    assert read_manifest(tmp_path / "plain.csv")[0].seq is None


@pytest.mark.parametrize("value", ["1.5", "x", "inf", "1e300"])
def test_a_bad_sequence_number_names_file_line_and_field(tmp_path, value):
    from vpr.datasets import read_manifest

    (tmp_path / "m.csv").write_text(f"path,lat,lng,seq\na.jpg,45,7,1\nb.jpg,45,7,{value}\n")
    with pytest.raises(InputError) as caught:
        read_manifest(tmp_path / "m.csv")
    assert (caught.value.line, caught.value.field) == (3, "seq")


def test_crops_keep_their_panoramas_sequence_order_through_crops_csv(tmp_path):
    """`vpr crop` then a build from crops.csv: the panoramas' `seq` travels with each crop."""
    from PIL import Image

    from tests.support.factories import textured_image
    from vpr.cropping import crop_records
    from vpr.datasets import read_manifest, read_panorama_metadata
    from vpr.panorama import PanoramaConfig

    (tmp_path / "panoramas").mkdir()
    for name in ("a", "b"):
        Image.fromarray(textured_image(ord(name), 112, 224)).save(tmp_path / "panoramas" / f"{name}.jpg")
    (tmp_path / "panoramas.csv").write_text("pano_id,lat,lng,heading,seq\na,45,7,0,7\nb,45,7.001,0,\n")
    panoramas = read_panorama_metadata(tmp_path / "panoramas.csv", "turin")
    config = PanoramaConfig(width=224, band_height=32, crop_count=3)
    crops = crop_records(panoramas, tmp_path / "out", config)
    assert [c.seq for c in crops] == [7, 7, 7, None, None, None]
    again = read_manifest(tmp_path / "out" / "crops.csv")
    assert [c.seq for c in again] == [7, 7, 7, None, None, None]
    assert [c.crop_index for c in again] == [0, 1, 2, 0, 1, 2]
