import numpy as np
import pytest

from vpr.errors import CorruptFileError, InputError, ModelMismatchError, NotFoundError
from vpr.gallery.store import GalleryStore
from vpr.geo import haversine_m
from vpr.images import decode_image


@pytest.fixture
def store(tmp_path):
    return GalleryStore(tmp_path / "store", keep=3)


def test_build_then_every_image_finds_itself(store, embedder, image_records):
    records = image_records(12)
    report = store.build("turin", records, embedder)
    assert (report.version, report.count, report.embedded, report.reused) == ("v000001", 12, 12, 0)
    gallery = store.open("turin")
    assert gallery.manifest["model_id"] == embedder.model_id and gallery.manifest["count"] == 12
    queries = embedder.embed_pixels([decode_image(r.path).pixels for r in records])
    hits = gallery.search(queries, 3, embedder.model_id)
    assert [row[0][1] for row in hits] == list(range(12))
    assert all(row[0][0] < 1e-4 for row in hits)


def test_adding_ten_percent_embeds_only_the_new_items(store, embedder, image_records):
    records = image_records(20)
    store.build("turin", records, embedder)
    before = embedder.images_embedded
    report = store.build("turin", image_records(2, start=20), embedder, add_to_current=True)
    assert (report.count, report.embedded, report.reused) == (22, 2, 20)
    assert embedder.images_embedded - before == 2  # the model really ran on 2 images only
    # Rebuilding the full set again embeds nothing at all.
    report = store.build("turin", records + image_records(2, start=20), embedder)
    assert report.embedded == 0 and embedder.images_embedded - before == 2


def test_remove_and_replace_need_no_model(store, embedder, image_records):
    records = image_records(10)
    store.build("turin", records, embedder)
    before = embedder.images_embedded
    report = store.remove("turin", ["p3", records[4].item_key])
    assert (report.count, report.removed) == (8, 2) and embedder.images_embedded == before
    keys = store.open("turin").items.column("key").to_pylist()
    assert "p3_0" not in keys and "p4_0" not in keys
    with pytest.raises(NotFoundError, match="none of"):
        store.remove("turin", ["nope"])


def test_model_change_means_full_reembed(store, embedder, image_records, model):
    from vpr.embedding import Embedder
    from vpr.models import load_model

    records = image_records(6)
    store.build("turin", records, embedder)
    other = Embedder(load_model(input_long_side=224))
    assert other.model_id != embedder.model_id
    report = store.build("turin", records, other)
    assert report.embedded == 6 and store.open("turin").model_id == other.model_id


def test_versions_rollback_and_gc(store, embedder, image_records):
    records = image_records(8)
    for size in (5, 6, 7, 8):
        store.build("turin", records[:size], embedder)
    assert store.versions("turin") == ["v000002", "v000003", "v000004"]  # keep=3 collected v000001
    store.rollback("turin", "v000002")
    assert store.current_version("turin") == "v000002" and store.open("turin").manifest["count"] == 6
    with pytest.raises(NotFoundError, match="has no version 'v000001'"):
        store.rollback("turin", "v000001")
    store.build("turin", records, embedder)  # v000005; v000002 is published no more
    assert store.versions("turin") == ["v000003", "v000004", "v000005"]  # v000002 collected at publish
    assert store.gc("turin", keep=1) == ["v000003", "v000004"]
    assert store.versions("turin") == ["v000005"]


def test_a_failed_build_leaves_the_published_version_intact(store, embedder, image_records, tmp_path):
    records = image_records(6)
    store.build("turin", records, embedder)
    broken = tmp_path / "images" / "img0003.jpg"
    broken.write_bytes(b"truncated")
    with pytest.raises(InputError, match="img0003.jpg: not a readable image"):
        store.build(
            "turin",
            image_records(0) + [records[0].__class__(path=str(broken), lat=45.0, lng=7.0, pano_id="new", crop_index=0)],
            embedder,
        )
    # A build killed while publishing leaves a staging folder; it is never served and gc removes it.
    staging = store.city_dir("turin") / "versions" / ".build-v000002-999"
    staging.mkdir()
    assert store.current_version("turin") == "v000001" and store.open("turin").manifest["count"] == 6
    store.gc("turin")
    assert not staging.exists()


def test_mismatched_model_id_is_refused(store, embedder, image_records):
    store.build("turin", image_records(3), embedder)
    with pytest.raises(ModelMismatchError, match="model other-model.*built with"):
        store.open("turin").search(np.zeros((1, embedder.descriptor_dim), np.float32), 1, "other-model")


def test_corrupt_files_are_named(store, embedder, image_records):
    store.build("turin", image_records(3), embedder, index_type="ivf-flat")  # flat has no index file
    folder = store.city_dir("turin") / "versions" / "v000001"
    index = folder / "index.faiss"
    index.write_bytes(index.read_bytes()[:100])
    with pytest.raises(CorruptFileError, match="index.faiss: checksum does not match"):
        store.open("turin")
    (folder / "manifest.json").write_text("{not json")
    with pytest.raises(CorruptFileError, match="manifest.json: manifest is not valid JSON"):
        store.open("turin")


def test_radius_filter_searches_only_inside_the_circle(store, embedder, image_records):
    records = image_records(30)
    store.build("turin", records, embedder)
    gallery = store.open("turin")
    center = (records[12].lat, records[12].lng)
    queries = embedder.embed_pixels([decode_image(records[0].path).pixels])  # its best match is outside
    [hits] = gallery.search(queries, 30, embedder.model_id, center=center, radius_m=150.0)
    inside = {i for i, r in enumerate(records) if haversine_m(*center, r.lat, r.lng) <= 150.0}
    assert {position for _, position in hits} == inside and 0 not in inside
    assert [d for d, _ in hits] == sorted(d for d, _ in hits)


@pytest.mark.parametrize("index_type", ["ivf-flat", "ivf-pq", "hnsw"])
def test_approximate_index_types(store, embedder, image_records, index_type):
    records = image_records(40)
    store.build("turin", records, embedder, index_type=index_type)
    gallery = store.open("turin")
    assert gallery.manifest["index_type"] == index_type
    queries = embedder.embed_pixels([decode_image(r.path).pixels for r in records[:5]])
    found = gallery.search(queries, 5, embedder.model_id, precision=5)
    assert sum(row[0][1] == i for i, row in enumerate(found)) >= 4
    with pytest.raises(InputError, match="precision is 0"):
        gallery.search(queries, 5, embedder.model_id, precision=9)


def test_bad_city_names_and_unknown_cities(store):
    with pytest.raises(InputError, match="not a valid city name"):
        store.city_dir("../etc")
    with pytest.raises(NotFoundError, match="no gallery for city 'rome'"):
        store.open("rome")
