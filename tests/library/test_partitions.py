"""A city split into partitions in the store: which rows each partition holds, how versions share them,
and that searching it partition by partition and merging equals searching it whole."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.cluster import MODEL_ID, publish, random_city, unit_rows
from vpr.errors import InputError
from vpr.gallery.store import GalleryStore
from vpr.search import LocalSearcher, SearchOptions


@pytest.fixture
def rows():
    return random_city(np.random.default_rng(11), "turin", 900, spread_m=2000)


def _keys(gallery) -> set[str]:
    return set(gallery.items.column("key").to_pylist())


def test_the_partitions_split_the_rows_by_place_and_keep_them_across_versions(tmp_path, rows):
    store = GalleryStore(tmp_path, segment_rows=100)
    publish(store, "turin", *rows, partitions=3)
    parts = [store.open("turin", partition=p) for p in range(3)]
    whole = store.open("turin")
    assert whole.partitions == 3 and whole.partition is None and len(whole.items) == 900
    assert set().union(*map(_keys, parts)) == _keys(whole) and sum(len(p.items) for p in parts) == 900
    assert all(250 <= len(p.items) <= 350 for p in parts)
    manifest = store.manifest("turin")
    assert [p["count"] for p in manifest["partitions"]] == [len(p.items) for p in parts]
    assert all(entry["partition"] in (0, 1, 2) for entry in manifest["segments"])
    for part in parts:  # a partition's bbox is its own rows'
        assert part.bounding_box()["min_lat"] == pytest.approx(float(part.lat.min()))

    store.revise("turin", remove=["a5", "a6"])  # whole panoramas: a revision shares the other segments
    revised = store.manifest("turin")
    kept = {entry["descriptors"]["file"] for entry in revised["segments"]}
    assert kept <= {entry["descriptors"]["file"] for entry in manifest["segments"]}
    for p in range(3):
        assert _keys(store.open("turin", partition=p)) == _keys(parts[p]) - {"a5_0", "a6_0"}
        assert _keys(store.open("turin", "v000001", partition=p)) == _keys(parts[p])  # rollback stays possible

    keys = _keys(store.open("turin"))
    store.revise("turin", partitions=2)  # a re-split moves every row: none of the 3-way segments is listed
    resplit = store.manifest("turin")
    assert not {e["items"]["file"] for e in resplit["segments"]} & {e["items"]["file"] for e in revised["segments"]}
    assert set().union(*(_keys(store.open("turin", partition=p)) for p in range(2))) == keys
    store.revise("turin", partitions=1)
    assert "partitions" not in store.manifest("turin") and _keys(store.open("turin", partition=0)) == keys


def test_a_split_city_searched_by_partition_equals_it_searched_whole(tmp_path, rows):
    split, single = GalleryStore(tmp_path / "split", segment_rows=64), GalleryStore(tmp_path / "whole")
    publish(split, "turin", *rows, partitions=4)
    publish(single, "turin", *rows)
    embedder = type("Descriptors", (), {"model_id": MODEL_ID})()
    queries = np.concatenate([rows[0][:5], np.random.default_rng(1).standard_normal((3, rows[0].shape[1]))])
    queries = (queries / np.linalg.norm(queries, axis=1, keepdims=True)).astype(np.float32)
    centre = (float(rows[1][0]), float(rows[2][0]))
    for options in (SearchOptions(k=12), SearchOptions(k=12, center=centre, radius_m=700.0)):
        got = LocalSearcher(split, embedder).search_descriptors(queries, options)
        want = LocalSearcher(single, embedder).search_descriptors(queries, options)
        assert [[p.item_key for p in row] for row in got] == [[p.item_key for p in row] for row in want]
        assert np.allclose([[p.distance for p in row] for row in got], [[p.distance for p in row] for row in want])


def test_an_approximate_split_city_has_an_index_per_partition(tmp_path):
    descriptors = unit_rows(np.random.default_rng(2), 24_000, 32)
    lat, lng = np.full(24_000, 45.0), np.linspace(7.6, 7.7, 24_000)
    store = GalleryStore(tmp_path)
    publish(store, "big", descriptors, lat, lng, partitions=2)
    store.revise("big", index_type="ivf-pq")
    folder = store.city_dir("big") / "versions" / store.current_version("big")
    assert sorted(p.name for p in folder.glob("index*")) == ["index-p000.faiss", "index-p001.faiss"]
    parts = [store.open("big", partition=p) for p in range(2)]
    assert [part.index.ntotal for part in parts] == [len(part.items) for part in parts]
    hits = parts[0].search(parts[0].descriptors([0]), 3, MODEL_ID)
    assert hits[0][0][1] == 0  # exact re-scoring finds the row itself first
    with pytest.raises(InputError, match="search it partition by partition"):
        store.open("big").search(descriptors[:1], 3, MODEL_ID)


def test_bad_partition_counts_and_numbers_are_refused_by_name(tmp_path, rows):
    store = GalleryStore(tmp_path)
    with pytest.raises(InputError, match="partitions must be an integer from 1 to 256, not 0"):
        publish(store, "turin", *rows, partitions=0)
    tiny = tuple(np.asarray(column)[:2] for column in rows)
    with pytest.raises(InputError, match="partition . of 16 would hold no item: split tiny into fewer"):
        publish(store, "tiny", *tiny, partitions=16)
    assert store.current_version("tiny") is None  # nothing was published
    publish(store, "turin", *rows, partitions=2)
    with pytest.raises(InputError, match="turin is split into 2 partitions: partition must be 0 to 1, not 2"):
        store.open("turin", partition=2)
