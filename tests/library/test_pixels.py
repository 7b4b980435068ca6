"""Raw-pixel differences for tiny frames (vpr.pixels): thumbnails, the store's `thumb` column, the rule that
picks pixels, and a sequence search that only pixels can get right.

The route galleries are published into a real store; their descriptors are noise (a tiny frame's descriptor
tells little), while each place's thumbnail is a distinct texture and each query frame's its place's at dusk
with pixel noise, a few pixels to the side: the sequence must find the route through the pixels.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa
import pytest
from PIL import Image

from tests.support.factories import textured_image
from vpr.errors import InputError
from vpr.gallery.store import GalleryStore
from vpr.pixels import (
    THUMB_BYTES,
    THUMB_HEIGHT,
    THUMB_WIDTH,
    file_thumbnail,
    patch_normalise,
    pixel_differences,
    query_thumbnails,
    thumbnail,
    tiny_frames,
    upload_thumbnails,
)
from vpr.sequence import SequenceOptions
from vpr.sequence_gallery import sequence_city

MODEL = "test-model-16"
DIM = 16
PLACES = 40


def scene(seed: int, brightness: float = 1.0, shift: int = 0) -> np.ndarray:
    """A tiny 64×32 colour frame of place `seed`, darker by `brightness`, its view `shift` px to the right."""
    wide = textured_image(1000 + seed, THUMB_HEIGHT, THUMB_WIDTH + 8)
    view = wide[:, 4 + shift : 4 + shift + THUMB_WIDTH].astype(np.float32) * brightness
    return np.clip(view, 0, 255).astype(np.uint8)


def test_patch_normalisation_keeps_structure_not_brightness_or_contrast():
    """SeqSLAM's reason for it: a dark and a lit view of one place compare by their structure. In raw grey
    the dark view is farther from its lit self than other places are; normalised it is the nearest."""
    for seed in (3, 4, 5):
        frame = scene(seed)
        dark = np.clip(frame.astype(np.float32) * 0.35 + 12, 0, 255).astype(np.uint8)
        others = [scene(other) for other in range(6, 10)]
        raw = [np.abs(frame.mean(2) - view.mean(2)).mean() for view in [dark, *others]]
        assert raw[0] > min(raw[1:])
        lit = thumbnail(frame).astype(int)
        assert lit.shape == (THUMB_HEIGHT, THUMB_WIDTH)
        normalised = [np.abs(lit - thumbnail(view).astype(int)).mean() for view in [dark, *others]]
        assert normalised[0] < 0.6 * min(normalised[1:])
    # Each patch is standardised on its own: its mean sits at mid-grey.
    patches = lit.reshape(4, 8, 8, 8).transpose(0, 2, 1, 3).reshape(32, 64)
    assert np.abs(patches.mean(axis=1) - 128).max() < 3


def test_a_flat_patch_becomes_mid_grey_not_noise():
    grey = np.full((32, 64), 77.0)
    grey[:8, :8] = np.arange(64).reshape(8, 8)
    out = patch_normalise(grey, 8)
    assert (out[8:, :] == 128).all() and out[:8, :8].std() > 10


def test_pixel_differences_are_the_mean_absolute_difference_and_tolerate_a_small_shift():
    rows = np.stack([thumbnail(scene(s)).ravel() for s in range(5)])
    d = pixel_differences(rows, rows, shift=0)
    assert d.shape == (5, 5) and np.allclose(np.diag(d), 0)
    expected = np.abs(rows[1].astype(int) - rows[2].astype(int)).mean()
    assert d[1, 2] == pytest.approx(expected, rel=1e-5)
    # The same thumbnails seen 3 px to the side (new columns at the edge): over the shared columns the
    # offset of 3 matches exactly, so within a shift of 4 each is its own place at distance 0.
    images = rows.reshape(5, THUMB_HEIGHT, THUMB_WIDTH)
    moved = np.concatenate([images[:, :, 3:], np.full((5, THUMB_HEIGHT, 3), 255, np.uint8)], axis=2)
    straight = pixel_differences(moved.reshape(5, -1), rows, shift=0)
    shifted = pixel_differences(moved.reshape(5, -1), rows, shift=4)
    assert np.allclose(np.diag(shifted), 0) and (np.diag(straight) > 10).all()
    assert (np.argmin(shifted, axis=1) == np.arange(5)).all()
    assert pixel_differences(moved.reshape(5, -1), rows, shift=2)[0, 0] > 10  # 3 px is past a shift of 2


def test_the_tiny_frames_rule_is_the_long_side():
    assert tiny_frames([(32, 64), (128, 96)])
    assert not tiny_frames([(32, 64), (100, 129)])
    assert not tiny_frames([])
    frames = [scene(1), scene(2)]
    assert query_thumbnails(frames, "auto").shape == (2, THUMB_BYTES)
    assert query_thumbnails(frames, "off") is None
    big = [textured_image(1, 240, 320)]
    assert query_thumbnails(big, "auto") is None and query_thumbnails(big, "on").shape == (1, THUMB_BYTES)


def test_uploads_are_thumbnailed_like_decoded_frames(tmp_path):
    path = tmp_path / "f.png"
    Image.fromarray(scene(5)).save(path)
    data = path.read_bytes()
    assert np.array_equal(upload_thumbnails([data], "auto")[0], query_thumbnails([scene(5)], "auto")[0])
    assert np.frombuffer(file_thumbnail(str(path)), np.uint8).tolist() == upload_thumbnails([data], "on")[0].tolist()
    big = tmp_path / "big.png"
    Image.fromarray(textured_image(2, 100, 200)).save(big)
    assert file_thumbnail(str(big)) is None and upload_thumbnails([big.read_bytes()], "auto") is None


# ---- the store ---------------------------------------------------------------------------------


def test_a_build_stores_thumbnails_of_tiny_images_only_and_answers_never_carry_them(tmp_path, embedder):
    from vpr.datasets import ImageRecord

    records = []
    for i, (height, width) in enumerate([(32, 64), (36, 64), (150, 200)]):
        path = tmp_path / f"img{i}.png"
        Image.fromarray(textured_image(i, height, width)).save(path)
        records.append(ImageRecord(path=str(path), lat=45.0 + i * 1e-3, lng=7.6, seq=i))
    store = GalleryStore(tmp_path / "store")
    store.build("tiny", records, embedder)
    gallery = store.open("tiny")
    thumbs = gallery.items.thumbnails([0, 1, 2])
    assert [t is None for t in thumbs] == [False, False, True]
    assert thumbs[0] == file_thumbnail(records[0].path) and len(thumbs[1]) == THUMB_BYTES
    assert "thumb" not in gallery.items.item(0) and "thumb" not in gallery.items.items_at([1])[0]
    # New metadata for the same image: the row is rewritten, its thumbnail kept without reading the file.
    moved = [dataclasses.replace(records[0], lat=45.5), *records[1:]]
    before = embedder.images_embedded
    store.build("tiny", moved, embedder)
    again = store.open("tiny")
    at = again.items.position_of(records[0].item_key)
    assert again.items.item(at)["lat"] == 45.5 and again.items.thumbnails([at])[0] == thumbs[0]
    assert embedder.images_embedded == before  # nothing re-embedded


def test_segments_written_before_the_thumb_column_read_as_without_thumbnails(tmp_path):
    from vpr.gallery.items import SCHEMA_BEFORE_THUMB
    from vpr.gallery.segments import read_item_segment, sha256_file

    table = pa.Table.from_pylist(
        [{"key": "a", "path": "/a.jpg", "lat": 45.0, "lng": 7.6, "seq": 3}], schema=SCHEMA_BEFORE_THUMB
    )
    scratch = tmp_path / "old.arrow"
    with pa.ipc.new_file(str(scratch), table.schema) as writer:
        writer.write_table(table)
    path = tmp_path / f"{sha256_file(scratch)}.arrow"
    scratch.rename(path)
    read = read_item_segment(path, path.stat().st_size, 1)
    assert read["thumb"].to_pylist() == [None] and read["seq"].to_pylist() == [3]


# ---- sequence search with pixels ---------------------------------------------------------------


def publish_tiny_route(store: GalleryStore, city: str, with_thumbs: bool = True):
    """PLACES places in a shuffled build order with `seq`; noise descriptors, each place's own texture."""
    rng = np.random.default_rng(5)
    items = []
    for place in rng.permutation(PLACES):
        items.append(
            {
                "key": f"p{place}",
                "path": f"/data/p{place}.png",
                "lat": 45.0 + place * 1e-4,
                "lng": 7.6,
                "seq": int(place),
                "thumb": thumbnail(scene(int(place))).tobytes() if with_thumbs else None,
            }
        )
    vectors = rng.normal(size=(PLACES, DIM)).astype(np.float32)
    store.publish(city, items, vectors / np.linalg.norm(vectors, axis=1, keepdims=True), MODEL, "flat")
    return store.open(city)


def drive(frames: int = 30, start: int = 4):
    """Frames along the route at 1×: dusk, pixel noise, 3 px to the side; noise descriptors."""
    rng = np.random.default_rng(9)
    truth = np.arange(start, start + frames)
    thumbs = []
    for place in truth:
        frame = scene(int(place), brightness=0.4, shift=3).astype(np.float32) + rng.normal(0, 12, (32, 64, 3))
        thumbs.append(thumbnail(np.clip(frame, 0, 255).astype(np.uint8)).ravel())
    descriptors = rng.normal(size=(frames, DIM)).astype(np.float32)
    return descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True), np.stack(thumbs), truth


def top1(rows, gallery) -> np.ndarray:
    return np.array([gallery.items.item(row[0].position)["seq"] for row in rows])


@pytest.mark.parametrize("cap", [10**6, 0], ids=["full matrix", "top-K candidates"])
def test_pixels_find_a_route_the_descriptors_cannot(tmp_path, cap):
    gallery = publish_tiny_route(GalleryStore(tmp_path), "rail")
    descriptors, thumbs, truth = drive()
    # Past the cap pixels reach only the index's candidates: here every place, so the path is exercised.
    options = dict(length=10, full_matrix_max_places=cap, candidates=PLACES)
    settled = slice(9, None)  # frames with a whole window

    def right(sequence, **thumbs_given) -> float:
        found = top1(sequence_city(gallery, descriptors, MODEL, 1, sequence, **thumbs_given), gallery)
        return float(np.mean(np.abs(found - truth)[settled] <= 1))

    assert right(SequenceOptions(**options, pixels="off")) <= 0.3
    # Pixels alone (weight 1): the descriptors here are pure noise, which any mix would carry along.
    assert right(SequenceOptions(**options, pixel_weight=1.0), thumbs=thumbs) >= 0.95


def test_auto_falls_back_to_descriptors_on_a_gallery_without_thumbnails_and_on_refuses(tmp_path):
    gallery = publish_tiny_route(GalleryStore(tmp_path), "rail", with_thumbs=False)
    descriptors, thumbs, _ = drive(12)
    off = sequence_city(gallery, descriptors, MODEL, 3, SequenceOptions(pixels="off"))
    auto = sequence_city(gallery, descriptors, MODEL, 3, SequenceOptions(), thumbs=thumbs)
    assert [[h.position for h in row] for row in auto] == [[h.position for h in row] for row in off]
    with pytest.raises(InputError) as refused:
        sequence_city(gallery, descriptors, MODEL, 3, SequenceOptions(pixels="on"), thumbs=thumbs)
    assert refused.value.field == "pixels"


def test_thumbnails_must_be_one_per_frame(tmp_path):
    gallery = publish_tiny_route(GalleryStore(tmp_path), "rail")
    descriptors, thumbs, _ = drive(12)
    with pytest.raises(InputError) as refused:
        sequence_city(gallery, descriptors, MODEL, 3, SequenceOptions(), thumbs=thumbs[:5])
    assert refused.value.field == "thumbnails"


@pytest.mark.parametrize(("kwargs", "field"), [({"pixels": "maybe"}, "pixels"), ({"pixel_weight": 0}, "pixel_weight")])
def test_pixel_options_name_the_bad_field(kwargs, field):
    with pytest.raises(InputError) as refused:
        SequenceOptions(**kwargs)
    assert refused.value.field == field


def test_thumbnails_travel_over_the_wire_and_change_the_router_cache_key():
    from services.router.cache import cache_key
    from vpr.cluster.requests import search_request
    from vpr.search import SearchOptions
    from vpr.wire import sequence_from_proto, thumbs_from_proto

    descriptors, thumbs, _ = drive(6)
    sequence = SequenceOptions(pixels="on", pixel_weight=0.4)
    with_pixels = search_request(descriptors, MODEL, SearchOptions(k=3), sequence=sequence, thumbs=thumbs)
    assert np.array_equal(thumbs_from_proto(with_pixels.sequence), thumbs)
    assert sequence_from_proto(with_pixels.sequence) == sequence
    without = search_request(descriptors, MODEL, SearchOptions(k=3), sequence=sequence)
    assert thumbs_from_proto(without.sequence) is None
    assert cache_key(with_pixels) != cache_key(without)


def test_vpr_search_compares_pixels_for_tiny_frames_only(tmp_path, model):
    """Through the public API: a gallery built from tiny images holds thumbnails; tiny frames then use them
    by default (auto = on), while the same frames enlarged past the rule search by descriptors (auto = off)."""
    import csv

    from vpr.api import VPR
    from vpr.embedding import Embedder

    rows = [["path", "lat", "lng", "frame"]]
    for place in range(16):
        path = tmp_path / f"g{place:02d}.png"
        Image.fromarray(scene(place)).save(path)
        rows.append([str(path), f"{45.0 + place * 1e-4:.6f}", "7.6", str(place)])
    manifest = tmp_path / "gallery.csv"
    with manifest.open("w", newline="") as handle:
        csv.writer(handle).writerows(rows)
    api = VPR(tmp_path / "store", progress=False, embedder=Embedder(model))
    api.build("rail", manifest)
    frames = [scene(place, brightness=0.5, shift=2) for place in range(2, 12)]

    def answers(images, pixels):
        found = api.search(images, k=3, sequence=SequenceOptions(length=5, pixels=pixels))
        return [[(p.item_key, p.sequence_score) for p in row] for row in found]

    assert answers(frames, "auto") == answers(frames, "on")
    assert answers(frames, "auto") != answers(frames, "off")
    enlarged = [np.asarray(Image.fromarray(f).resize((256, 128))) for f in frames]
    assert answers(enlarged, "auto") == answers(enlarged, "off")


def test_thumbnails_decode_as_every_tier_does_a_16_bit_grey_frame_is_its_8_bit_self(tmp_path):
    """Through vpr.images' one decoder: a 16-bit grey PNG scales to 8 bits, where PIL's own convert("L")
    would clip it to white, and its thumbnail is the 8-bit frame's."""
    grey = scene(7).mean(axis=2).astype(np.uint8)
    eight, sixteen = tmp_path / "g8.png", tmp_path / "g16.png"
    Image.fromarray(grey).save(eight)
    Image.fromarray(grey.astype(np.uint16) * 257).save(sixteen)  # 0-255 → 0-65535
    a = np.frombuffer(file_thumbnail(str(eight)), np.uint8).astype(int)
    b = np.frombuffer(file_thumbnail(str(sixteen)), np.uint8).astype(int)
    assert np.abs(a - b).mean() < 1.0
    assert np.array_equal(upload_thumbnails([sixteen.read_bytes()], "auto")[0], b)


def test_a_gallery_missing_only_removed_thumbnails_still_compares_pixels(tmp_path):
    """The count of items without a thumbnail ignores rows a version removed (they stay in the shared
    segment), and counts live ones."""
    from vpr.sequence_gallery import has_thumbnails

    store = GalleryStore(tmp_path)
    gallery = publish_tiny_route(store, "rail")
    items = gallery.items.items_at(np.arange(PLACES))
    for item, position in zip(items, range(PLACES)):
        item["thumb"] = None if item["key"] in ("p0", "p1") else gallery.items.thumbnails([position])[0]
    store.publish("rail", items, gallery.descriptors(np.arange(PLACES)), MODEL, "flat")
    mixed = store.open("rail")
    assert not has_thumbnails(mixed) and mixed.items.missing("thumb") == 2
    store.remove("rail", ["p0", "p1"])
    cleaned = store.open("rail")
    assert len(cleaned.items.rows.removed) == 2  # the segment is shared, its two rows marked removed
    assert has_thumbnails(cleaned) and cleaned.items.missing("thumb") == 0
