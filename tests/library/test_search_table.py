"""A hot swap holds one IVF-PQ search table at a time: the new version opens without its precomputed
distance table, and the table moves over once searches in flight on the old version let go."""

from __future__ import annotations

import shutil
import threading

import faiss
import numpy as np
import pytest

from tests.library.test_store_segments import item_columns, unit_rows
from vpr.gallery.index import search_table_bytes
from vpr.gallery.store import GalleryStore, move_search_table

MODEL = "test-model-d16"
COUNT = 3000


@pytest.fixture
def store(tmp_path):
    store = GalleryStore(tmp_path)
    rng = np.random.default_rng(11)
    store.publish("turin", item_columns(0, COUNT), unit_rows(rng, COUNT), MODEL, "ivf-pq")
    store.revise("turin", item_columns(COUNT, 30), unit_rows(rng, 30), remove=["p1", "p2"])
    return store


def hits(version, queries):
    return version.search(queries, 10, MODEL, precision=3)


def test_a_version_opened_without_its_search_table_finds_the_same_hits(store):
    queries = unit_rows(np.random.default_rng(3), 20)
    full = store.open("turin")
    bare = store.open("turin", search_table=False)
    assert search_table_bytes(full.index) > 0 and search_table_bytes(bare.index) == 0
    assert hits(bare, queries) == hits(full, queries)


def test_the_table_moves_only_once_searches_in_flight_let_go_of_the_old_one(store):
    first, second = store.versions("turin")[-2:]
    queries = unit_rows(np.random.default_rng(4), 20)
    old = store.open("turin", first)
    new = store.open("turin", second, search_table=False)
    before = hits(old, queries), hits(new, queries)
    table = search_table_bytes(old.index)
    in_flight = old.index  # what a search that began before the swap holds
    moving = threading.Thread(target=move_search_table, args=(old, new))
    moving.start()
    moving.join(0.5)
    assert moving.is_alive(), "the new table must wait for the search in flight"
    assert search_table_bytes(old.index) == 0 and search_table_bytes(new.index) == 0
    assert search_table_bytes(in_flight) == table
    del in_flight
    moving.join(5)
    assert not moving.is_alive()
    assert search_table_bytes(new.index) > 0 and search_table_bytes(old.index) == 0
    assert (hits(old, queries), hits(new, queries)) == before  # both still serve, the same hits


def test_a_search_table_still_held_past_the_wait_does_not_block_the_swap(store):
    first, second = store.versions("turin")[-2:]
    old, new = store.open("turin", first), store.open("turin", second, search_table=False)
    held = old.index
    move_search_table(old, new, wait_s=0.05)
    assert search_table_bytes(new.index) > 0 and search_table_bytes(held) > 0


def test_an_old_version_removed_from_disk_meanwhile_keeps_its_table_and_serves(store):
    first, second = store.versions("turin")[-2:]
    queries = unit_rows(np.random.default_rng(6), 20)
    old, new = store.open("turin", first), store.open("turin", second, search_table=False)
    before = hits(old, queries)
    shutil.rmtree(store.city_dir("turin") / "versions" / first)  # as gc does past `keep`
    move_search_table(old, new)
    assert search_table_bytes(old.index) > 0 and search_table_bytes(new.index) > 0
    assert hits(old, queries) == before


def test_indexes_without_a_table_are_left_as_they_are(tmp_path):
    store = GalleryStore(tmp_path)
    rng = np.random.default_rng(5)
    store.publish("turin", item_columns(0, COUNT), unit_rows(rng, COUNT), MODEL, "flat")
    store.publish("milan", item_columns(0, COUNT, "milan"), unit_rows(rng, COUNT), MODEL, "hnsw")
    for city in ("turin", "milan"):
        version = store.open(city, search_table=False)
        index = version.index
        assert search_table_bytes(index) is None
        assert version.set_search_table(True) is None and version.index is index


def test_a_table_faiss_would_not_build_is_not_read_for_again(store, monkeypatch):
    """Past faiss's precomputed_table_max_bytes, faiss reads an IVF-PQ index without its table whatever it
    is asked: moving the table then re-reads nothing, and the hits stay those of a search with a table."""
    queries = unit_rows(np.random.default_rng(7), 20)
    expected = hits(store.open("turin"), queries)
    monkeypatch.setattr(faiss.cvar, "precomputed_table_max_bytes", 1024)
    version = store.open("turin")
    index = version.index
    assert search_table_bytes(index) is None and int(faiss.downcast_index(index).precomputed_table.size()) == 0
    assert version.set_search_table(True) is None and version.index is index
    assert hits(version, queries) == expected
