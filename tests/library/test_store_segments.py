"""The segmented gallery store: streaming publishes, columnar items, shared segments, gc, crashes, old format."""

from __future__ import annotations

import hashlib
import json
import os

import faiss
import numpy as np
import pyarrow as pa
import pytest

from vpr.errors import CorruptFileError, InputError
from vpr.gallery.items import item_table
from vpr.gallery.store import GalleryStore
from vpr.geo import haversine_m

DIM = 16
MODEL = "test-model-d16"


def unit_rows(rng: np.random.Generator, count: int, dim: int = DIM) -> np.ndarray:
    rows = rng.standard_normal((count, dim)).astype(np.float32)
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def item_columns(start: int, count: int, city: str = "turin") -> pa.Table:
    """A table of the item columns (no per-item dicts), positions spread over ~2 km."""
    index = np.arange(start, start + count)
    return pa.table(
        {
            "key": [f"p{i}_0" for i in index],
            "path": [f"/images/{i:06d}.jpg" for i in index],
            "lat": 45.07 + (index % 97) * 2e-4,
            "lng": 7.68 + (index // 97 % 97) * 2e-4,
            "city": [city] * count,
            "pano_id": [f"p{i}" for i in index],
            "crop_index": np.zeros(count, np.int64),
        }
    )


def disk_bytes(folder) -> int:
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())


def listed_segments(store: GalleryStore, city: str) -> set[str]:
    names = set()
    for version in store.versions(city):
        for entry in store.manifest(city, version)["segments"]:
            names.update((entry["descriptors"]["file"], entry["items"]["file"]))
    return names


@pytest.fixture
def rng():
    return np.random.default_rng(3)


@pytest.mark.parametrize("index_type", ["flat", "ivf-pq"])
def test_streaming_publish_equals_publishing_one_array(tmp_path, rng, index_type):
    descriptors, items = unit_rows(rng, 1000), item_columns(0, 1000)
    whole = GalleryStore(tmp_path / "whole")
    whole.publish("turin", items, descriptors, MODEL, index_type)
    streamed = GalleryStore(tmp_path / "streamed", segment_rows=300)
    segments = streamed.segments_dir("turin")

    def descriptor_chunks():
        for start in range(0, 1000, 137):
            if start >= 600:  # two segments of 300 rows are on disk before the stream ends
                assert len(list(segments.glob("*.f32"))) >= 2
            yield descriptors[start : start + 137]

    streamed.publish(
        "turin", (items.slice(s, 137) for s in range(0, 1000, 137)), descriptor_chunks(), MODEL, index_type
    )
    one, many = whole.open("turin"), streamed.open("turin")
    assert len(many.manifest["segments"]) == 4 and len(one.manifest["segments"]) == 1
    for name in ("key", "path", "lat", "pano_id", "crop_index"):
        assert many.items.column(name).to_pylist() == one.items.column(name).to_pylist()
    np.testing.assert_array_equal(many.descriptors(np.arange(1000)), descriptors)
    queries = descriptors[::50] + 0.01
    assert many.search(queries, 5, MODEL) == one.search(queries, 5, MODEL)


def test_exact_search_matches_brute_force_with_removed_rows_and_a_circle(tmp_path, rng):
    store = GalleryStore(tmp_path / "store", segment_rows=200)
    descriptors, items = unit_rows(rng, 1000), item_columns(0, 1000)
    store.publish("turin", items, descriptors, MODEL, "flat")
    doomed = [f"p{i}" for i in rng.choice(1000, 40, replace=False)]
    store.revise("turin", remove=doomed)
    gallery = store.open("turin")
    assert len(gallery.items) == 960 and gallery.manifest["files"]["removed.npy"]
    live = np.array([i for i in range(1000) if f"p{i}" not in doomed])
    queries = unit_rows(rng, 4)
    distances = ((queries[:, None, :] - descriptors[live][None]) ** 2).sum(-1)
    for row, want in zip(gallery.search(queries, 10, MODEL), np.argsort(distances, axis=1)[:, :10]):
        assert [position for _, position in row] == list(want)  # positions number the live rows
    centre = (float(items["lat"][500].as_py()), float(items["lng"][500].as_py()))
    inside = haversine_m(*centre, items["lat"].to_numpy()[live], items["lng"].to_numpy()[live]) <= 120.0
    [row] = gallery.search(queries[:1], 50, MODEL, center=centre, radius_m=120.0)
    want = np.flatnonzero(inside)[np.argsort(distances[0][inside])][:50]
    assert 0 < len(row) and [position for _, position in row] == list(want)


def test_item_columns_round_trip_with_missing_values(tmp_path, rng):
    store = GalleryStore(tmp_path / "store")
    items = [
        {"key": "a_0", "path": "/a.jpg", "lat": 45.0, "lng": 7.0, "city": "turin", "date": "2016-09",
         "heading": 90.0, "pano_id": "a", "crop_index": 0, "pano_path": "/pano/a.jpg", "seq": 4},
        {"key": "b", "path": "/b.jpg", "lat": 45.1, "lng": 7.1, "city": "turin", "date": None,
         "heading": None, "pano_id": None, "crop_index": None, "pano_path": None, "seq": None},
    ]  # fmt: skip
    store.publish("turin", items, unit_rows(rng, 2), MODEL, "flat")
    gallery = store.open("turin")
    assert [gallery.items.item(0), gallery.items.item(1)] == items
    assert gallery.items.items_at([1, 0]) == items[::-1]
    np.testing.assert_array_equal(gallery.items.lat, [45.0, 45.1])
    assert gallery.items.column("heading").to_pylist() == [90.0, None]
    assert gallery.items.position_of("b") == 1 and gallery.items.position_of("nope") is None
    assert list(gallery.items.positions_where("pano_id", ["a"])) == [0]
    with pytest.raises(InputError, match="field 'lat'"):
        store.publish("turin", [{"key": "c", "path": "/c.jpg", "lng": 7.0}], unit_rows(rng, 1), MODEL, "flat")
    with pytest.raises(InputError, match="different numbers of chunks"):
        store.publish("turin", [items[:1], items[1:]], [unit_rows(rng, 1)], MODEL, "flat")


def test_three_versions_one_percent_apart_share_segments_and_gc_frees_the_rest(tmp_path, rng):
    store = GalleryStore(tmp_path / "store", keep=3, segment_rows=250)
    store.publish("turin", item_columns(0, 2000), unit_rows(rng, 2000), MODEL, "flat")
    one_version = disk_bytes(store.city_dir("turin"))
    order = rng.permutation(2000)
    for step in (1, 2):
        doomed = [f"p{i}" for i in order[20 * step : 20 * step + 20]]
        added = 2000 + 20 * step
        store.revise("turin", item_columns(added, 20), unit_rows(rng, 20), remove=doomed)
    assert store.versions("turin") == ["v000001", "v000002", "v000003"]
    assert disk_bytes(store.city_dir("turin")) < 1.2 * one_version  # not 3×: the segments are shared
    first, last = (store.manifest("turin", v)["segments"] for v in ("v000001", "v000003"))
    assert {e["descriptors"]["file"] for e in first} <= {e["descriptors"]["file"] for e in last}

    # Removing most of the rows of the first segment copies its survivors: that file is v1..v3's only.
    gallery = store.open("turin")
    first_segment = set(gallery.items.table.slice(0, 250)["pano_id"].to_pylist())
    store.revise("turin", remove=sorted(first_segment)[:200])
    only_old = first[0]["descriptors"]["file"]
    assert only_old not in {e["descriptors"]["file"] for e in store.manifest("turin")["segments"]}
    assert (store.segments_dir("turin") / only_old).exists()  # v2 and v3 (kept) still list it
    store.gc("turin", keep=1)
    assert store.versions("turin") == ["v000004"]
    on_disk = {path.name for path in store.segments_dir("turin").iterdir()}
    assert on_disk == listed_segments(store, "turin") and only_old not in on_disk
    assert not len(store.open("turin").items.positions_where("pano_id", sorted(first_segment)[:200]))


def test_rollback_to_a_version_whose_segments_are_shared(tmp_path, rng):
    store = GalleryStore(tmp_path / "store", keep=3, segment_rows=100)
    descriptors = unit_rows(rng, 500)
    store.publish("turin", item_columns(0, 500), descriptors, MODEL, "flat")
    queries = descriptors[:5] + 0.01
    before = store.open("turin").search(queries, 5, MODEL)
    store.revise("turin", item_columns(500, 5), unit_rows(rng, 5), remove=["p0", "p1", "p2"])
    store.revise("turin", remove=["p3"])
    assert len(store.open("turin").items) == 501
    store.rollback("turin", "v000001")
    gallery = store.open("turin")
    assert gallery.version == "v000001" and len(gallery.items) == 500
    assert gallery.search(queries, 5, MODEL) == before
    np.testing.assert_array_equal(gallery.descriptors(np.arange(500)), descriptors)


def test_a_build_killed_midway_leaves_the_previous_version_and_its_segments(tmp_path, rng):
    store = GalleryStore(tmp_path / "store", segment_rows=100)
    descriptors = unit_rows(rng, 300)
    store.publish("turin", item_columns(0, 300), descriptors, MODEL, "flat")
    kept = listed_segments(store, "turin")

    def dying_chunks():
        for start in range(0, 1000, 50):
            if start == 400:
                raise RuntimeError("killed")
            yield unit_rows(rng, 50)

    with pytest.raises(RuntimeError, match="killed"):
        store.revise("turin", (item_columns(1000 + s, 50) for s in range(0, 1000, 50)), dying_chunks())
    assert store.current_version("turin") == "v000001" and store.versions("turin") == ["v000001"]
    on_disk = {path.name for path in store.segments_dir("turin").iterdir()}
    assert kept <= on_disk and len(on_disk - kept) == 8  # the 4 sealed segments of the killed build
    gallery = store.open("turin")
    assert gallery.search(descriptors[:3], 1, MODEL) == [[(pytest.approx(0, abs=1e-5), i)] for i in range(3)]
    store.gc("turin")
    assert {path.name for path in store.segments_dir("turin").iterdir()} == kept
    assert not list(store.city_dir("turin").glob("versions/.build-*"))


def one_flipped_byte(tmp_path, rng):
    """A published city whose one descriptor segment has one byte flipped: (store, its segment entry, the
    segment's path, the flipped bytes)."""
    store = GalleryStore(tmp_path / "store")
    store.publish("turin", item_columns(0, 50), unit_rows(rng, 50), MODEL, "flat")
    [entry] = store.manifest("turin")["segments"]
    descriptors = store.segments_dir("turin") / entry["descriptors"]["file"]
    data = bytearray(descriptors.read_bytes())
    data[100] ^= 0xFF
    descriptors.write_bytes(bytes(data))
    stat = descriptors.stat()
    os.utime(descriptors, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))  # a write moves mtime
    return store, entry, descriptors, data


def test_an_items_only_open_checks_sizes_but_reads_no_descriptor_bytes(tmp_path, rng):
    """The gateway's catalog lists items of cities it never searches: hashing their descriptors on every new
    version would read the whole city (51 GB at 10^7 crops). A truncated segment is still refused."""
    store, _, descriptors, data = one_flipped_byte(tmp_path, rng)  # same size: only a hash finds it
    listed = store.open("turin", items_only=True)
    assert len(listed.items) == 50 and listed.items.item(3)["key"] == "p3_0" and listed.index is None
    with pytest.raises(InputError, match="opened for its items only") as refused:
        listed.search(unit_rows(rng, 1), 1, MODEL)
    assert refused.value.field == "items_only"
    with pytest.raises(CorruptFileError, match="segment's checksum does not match"):
        store.open("turin")
    descriptors.write_bytes(bytes(data[:-4]))
    with pytest.raises(CorruptFileError, match="segment holds 3196 bytes"):
        store.open("turin", items_only=True)


def test_a_corrupt_segment_is_named(tmp_path, rng):
    store, entry, descriptors, data = one_flipped_byte(tmp_path, rng)
    with pytest.raises(CorruptFileError, match=f"{entry['descriptors']['file']}: segment's checksum does not match"):
        store.open("turin")
    descriptors.write_bytes(bytes(data[:-4]))
    with pytest.raises(CorruptFileError, match=f"{entry['descriptors']['file']}: segment holds 3196 bytes"):
        store.open("turin")
    descriptors.write_bytes(bytes(data[:100]) + bytes([data[100] ^ 0xFF]) + bytes(data[101:]))
    store.open("turin")  # whole again
    items = store.segments_dir("turin") / entry["items"]["file"]
    items.unlink()
    with pytest.raises(CorruptFileError, match=f"{entry['items']['file']}: segment is missing"):
        store.open("turin")


def write_old_format_version(store: GalleryStore, city: str, items: list[dict], descriptors: np.ndarray) -> None:
    """A version as the store wrote it before segments: everything in the version folder."""
    folder = store.city_dir(city) / "versions" / "v000001"
    folder.mkdir(parents=True)
    (folder / "items.jsonl").write_text("".join(json.dumps(item) + "\n" for item in items))
    np.save(folder / "descriptors.npy", descriptors)
    index = faiss.IndexFlatL2(descriptors.shape[1])
    index.add(descriptors)
    faiss.write_index(index, str(folder / "index.faiss"))
    files = {
        name: hashlib.sha256((folder / name).read_bytes()).hexdigest()
        for name in ("items.jsonl", "descriptors.npy", "index.faiss")
    }
    lat, lng = [item["lat"] for item in items], [item["lng"] for item in items]
    manifest = {
        "city": city,
        "version": "v000001",
        "parent_version": None,
        "model_id": MODEL,
        "descriptor_dim": descriptors.shape[1],
        "metric": "l2",
        "index_type": "flat",
        "count": len(items),
        "bbox": {"min_lat": min(lat), "min_lng": min(lng), "max_lat": max(lat), "max_lng": max(lng)},
        "files": files,
    }
    (folder / "manifest.json").write_text(json.dumps(manifest))
    (store.city_dir(city) / "CURRENT").write_text("v000001")


def test_an_old_format_version_still_serves_and_the_next_build_moves_it_into_segments(tmp_path, rng):
    store = GalleryStore(tmp_path / "store")
    descriptors = unit_rows(rng, 40)
    # As answers see items: without the derived `thumb` column (old versions have none anyway).
    items = item_table(item_columns(0, 40)).drop_columns(["thumb"]).to_pylist()
    write_old_format_version(store, "turin", items, descriptors)
    old = store.open("turin")
    assert old.items.item(7) == items[7] and len(old.items) == 40
    assert [row[0][1] for row in old.search(descriptors[:4], 1, MODEL)] == [0, 1, 2, 3]
    store.revise("turin", remove=["p0"])
    new = store.open("turin")
    assert new.manifest["format"] == 2 and len(new.items) == 39 and new.items.item(0) == items[1]
    np.testing.assert_array_equal(new.descriptors(np.arange(39)), descriptors[1:])
    assert len(store.open("turin", "v000001").items) == 40  # the old version stays openable for rollback
    (store.city_dir("turin") / "versions" / "v000001" / "items.jsonl").write_text("{}\n")
    with pytest.raises(CorruptFileError, match="items.jsonl: checksum does not match"):
        store.open("turin", "v000001")
