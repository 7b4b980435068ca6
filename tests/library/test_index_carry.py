"""A revision carries its parent's IVF index over (trained lists and codebooks, the codes of its rows)
instead of training and coding every row again, until enough has changed since the training."""

from __future__ import annotations

import faiss
import numpy as np
import pytest

from tests.library.test_store_segments import item_columns, unit_rows
from vpr.gallery.segments import carried_positions
from vpr.gallery.store import GalleryStore, index_file

MODEL = "test-model-d16"
COUNT = 3000


def index_of(store: GalleryStore, city: str, partition: int | None = None) -> faiss.Index:
    version = store.current_version(city)
    return faiss.read_index(str(store.city_dir(city) / "versions" / version / index_file(partition)))


def stored_rows(index: faiss.Index) -> dict[int, np.ndarray]:
    """Each id's stored vector, read from an IVF-Flat index's lists."""
    ivf = faiss.extract_index_ivf(index)
    lists, rows = ivf.invlists, {}
    for number in range(ivf.nlist):
        size = lists.list_size(number)
        ids = faiss.rev_swig_ptr(lists.get_ids(number), size)
        codes = faiss.rev_swig_ptr(lists.get_codes(number), size * lists.code_size).view(np.float32)
        for at, row in enumerate(ids.tolist()):
            assert row not in rows, f"row {row} is in two lists"
            rows[row] = codes.reshape(size, -1)[at].copy()  # a view would outlive the index
    return rows


def centroids(index: faiss.Index) -> np.ndarray:
    ivf = faiss.extract_index_ivf(index)
    return ivf.quantizer.reconstruct_n(0, ivf.nlist)


def assert_holds_exactly_its_rows(store: GalleryStore, city: str, partition: int | None = None) -> None:
    version = store.open(city, partition=partition)
    rows = stored_rows(index_of(store, city, partition))
    assert sorted(rows) == list(range(len(version.items)))
    stored = np.stack([rows[p] for p in range(len(version.items))])
    np.testing.assert_array_equal(stored, version.descriptors(np.arange(len(version.items))))


@pytest.fixture
def rng():
    return np.random.default_rng(5)


def revision(store: GalleryStore, rng, start: int, added: int, removed: list[str], city: str = "turin") -> None:
    store.revise(city, item_columns(start, added), unit_rows(rng, added), remove=removed)


def test_a_revision_carries_its_parents_index_with_every_row_renumbered(tmp_path, rng):
    store = GalleryStore(tmp_path, segment_rows=500)
    store.publish("turin", item_columns(0, COUNT), unit_rows(rng, COUNT), MODEL, "ivf-flat")
    parent = index_of(store, "turin")
    # 20 rows out of every segment but one, 300 of the segment holding rows 1000-1499 (copied, not shared),
    # 40 new rows and 5 replaced ones (same key, new descriptor)
    removed = [f"p{i}" for i in range(5, COUNT, 150)] + [f"p{i}" for i in range(1000, 1300)]
    revision(store, rng, COUNT, 40, removed)
    revision(store, rng, 10, 5, [])
    manifest = store.manifest("turin")
    assert manifest["count"] == COUNT - len(set(removed)) + 40
    assert manifest["index_training"] == {"rows": COUNT, "changed": len(set(removed)) + 40 + 2 * 5}
    np.testing.assert_array_equal(centroids(index_of(store, "turin")), centroids(parent))
    assert_holds_exactly_its_rows(store, "turin")
    version = store.open("turin")
    own = version.descriptors(np.arange(len(version.items)))
    hits = [found[0] for found in version.search(own, 1, MODEL, precision=5)]
    assert [position for _, position in hits] == list(range(len(own)))
    assert max(distance for distance, _ in hits) < 1e-5


def test_an_ivf_pq_revision_finds_its_new_rows_and_never_its_removed_ones(tmp_path, rng):
    store = GalleryStore(tmp_path, segment_rows=500)
    store.publish("turin", item_columns(0, COUNT), unit_rows(rng, COUNT), MODEL, "ivf-pq")
    added = unit_rows(rng, 30)
    store.revise("turin", item_columns(COUNT, 30), added, remove=[f"p{i}" for i in range(0, 300, 3)])
    version = store.open("turin")
    assert version.manifest["index_training"]["changed"] == 130
    assert index_of(store, "turin").ntotal == len(version.items) == COUNT - 70
    hits = [found[0][1] for found in version.search(added, 1, MODEL, precision=5)]
    assert [version.items.item(p)["key"] for p in hits] == [f"p{i}_0" for i in range(COUNT, COUNT + 30)]
    hits = version.search(unit_rows(rng, 50), 20, MODEL, precision=5)
    found = {version.items.item(p)["pano_id"] for row in hits for _, p in row}
    assert not found & {f"p{i}" for i in range(0, 300, 3)}


def test_past_the_retrain_share_the_index_is_trained_afresh(tmp_path, rng):
    store = GalleryStore(tmp_path, segment_rows=500, retrain_after=0.05)
    store.publish("turin", item_columns(0, COUNT), unit_rows(rng, COUNT), MODEL, "ivf-flat")
    revision(store, rng, COUNT, 60, [f"p{i}" for i in range(60)])  # 120 of 3000 changed: carried
    assert store.manifest("turin")["index_training"] == {"rows": COUNT, "changed": 120}
    parent = index_of(store, "turin")
    revision(store, rng, COUNT + 60, 20, [f"p{i}" for i in range(60, 80)])  # 160 in all, past 150
    assert store.manifest("turin")["index_training"] == {"rows": COUNT, "changed": 0}
    assert not np.array_equal(centroids(index_of(store, "turin")), centroids(parent))
    assert_holds_exactly_its_rows(store, "turin")


def test_with_retrain_after_zero_every_version_is_trained_afresh(tmp_path, rng):
    store = GalleryStore(tmp_path, retrain_after=0.0)
    store.publish("turin", item_columns(0, COUNT), unit_rows(rng, COUNT), MODEL, "ivf-flat")
    parent = index_of(store, "turin")
    revision(store, rng, COUNT, 1, [])
    assert store.manifest("turin")["index_training"] == {"rows": COUNT + 1, "changed": 0}
    assert not np.array_equal(centroids(index_of(store, "turin")), centroids(parent))


def test_each_partition_carries_its_own_index_and_a_new_split_retrains(tmp_path, rng):
    store = GalleryStore(tmp_path, segment_rows=400)
    store.publish("turin", item_columns(0, COUNT), unit_rows(rng, COUNT), MODEL, "ivf-flat", partitions=2)
    parents = [index_of(store, "turin", p) for p in (0, 1)]
    revision(store, rng, COUNT, 50, [f"p{i}" for i in range(0, 500, 10)])
    assert store.manifest("turin")["index_training"] == {"rows": COUNT, "changed": 100}
    for partition in (0, 1):
        np.testing.assert_array_equal(centroids(index_of(store, "turin", partition)), centroids(parents[partition]))
        assert_holds_exactly_its_rows(store, "turin", partition)
    store.revise("turin", partitions=3)
    assert store.manifest("turin")["index_training"] == {"rows": COUNT, "changed": 0}
    for partition in (0, 1, 2):
        assert_holds_exactly_its_rows(store, "turin", partition)


def test_a_flat_city_has_no_training_record(tmp_path, rng):
    store = GalleryStore(tmp_path)
    store.publish("turin", item_columns(0, 100), unit_rows(rng, 100), MODEL, "flat")
    assert "index_training" not in store.manifest("turin")


def test_carried_positions_follow_shared_segments_and_drop_the_rest():
    def entry(name: str, rows: int) -> dict:
        return {"rows": rows, "descriptors": {"file": name + ".f32"}, "items": {"file": name + ".arrow"}}

    a, b, c, d = entry("a", 3), entry("b", 4), entry("c", 2), entry("d", 5)
    # old: a b c, rows 1 (of a) and 5 (of b) removed; new: a, c listed again, then a new segment d,
    # with a's row 1 still removed and c's first row removed too
    old_removed, new_removed = np.array([1, 5]), np.array([1, 3])
    moved = carried_positions([a, b, c], old_removed, [a, c, d], new_removed)
    # old positions: a0 a2 | b0 b2 b3 | c0 c1 ; new positions: a0 a2 | c1 | d0..d4
    np.testing.assert_array_equal(moved, [0, 1, -1, -1, -1, -1, 2])
