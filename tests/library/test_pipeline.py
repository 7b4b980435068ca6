"""Panoramas → crops → gallery → search, and the demo check, on a tiny synthetic city."""

from pathlib import Path

import pytest

from vpr.api import VPR
from vpr.datasets import read_manifest
from vpr.demo import build_demo, check_demo
from vpr.geo import haversine_m

CITY = {"turin": (45.0703, 7.6869)}


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory, model):
    from vpr.embedding import Embedder

    root = tmp_path_factory.mktemp("demo")
    api = VPR(root / "store", progress=False, embedder=Embedder(model))
    build_demo(api, root / "data", panoramas=6, queries=4, cities=CITY)
    return api, root / "data"


def test_panoramas_become_seven_crops_each_with_bands_and_pois(tiny_demo):
    api, data = tiny_demo
    gallery = api.store.open("turin")
    assert gallery.manifest["count"] == 42 and len(gallery.pois) > 0
    by_pano = {}
    for item in gallery.items.iter_items():
        by_pano.setdefault(item["pano_id"], []).append(item)
        assert Path(item["path"]).exists() and Path(item["pano_path"]).exists()
    assert len(by_pano) == 6 and all(sorted(i["crop_index"] for i in v) == list(range(7)) for v in by_pano.values())
    first = next(iter(by_pano.values()))
    headings = sorted(i["heading"] for i in first)
    gaps = [(b - a) for a, b in zip(headings, headings[1:])]
    assert gaps == pytest.approx([360 / 7] * 6)


def test_rebuilding_the_demo_reuses_everything(tiny_demo):
    api, data = tiny_demo
    version = api.store.current_version("turin")
    assert build_demo(api, data, panoramas=6, queries=4, cities=CITY) == []
    assert api.store.current_version("turin") == version


def test_search_returns_positions_and_nearest_metro(tiny_demo):
    api, data = tiny_demo
    [query] = read_manifest(data / "turin" / "queries.csv", "turin")[:1]
    [predictions] = api.search([query.path], k=5)
    assert len(predictions) == 5 and [p.rank for p in predictions] == [1, 2, 3, 4, 5]
    assert all(p.metro.endswith(" Km") and " a " in p.metro for p in predictions)
    assert sum(p.confidence for p in predictions) == pytest.approx(100, abs=3)
    assert predictions[0].distance <= predictions[-1].distance
    # A radius filter around a far corner of the city only returns items inside it.
    items = api.store.open("turin").items
    far = items.item(len(items) - 1)
    [inside] = api.search([query.path], k=5, center=(far["lat"], far["lng"]), radius_m=30)
    assert inside and all(haversine_m(far["lat"], far["lng"], p.lat, p.lng) <= 30 for p in inside)


def test_demo_check_reports_rate_and_chance_with_count(tiny_demo):
    api, data = tiny_demo
    check = check_demo(api, data, cities=["turin"])
    assert check["count"] == 4 and 0.0 <= check["chance"] <= 1.0
    assert "over 4 queries" in check["summary"] and "random prediction" in check["summary"]
