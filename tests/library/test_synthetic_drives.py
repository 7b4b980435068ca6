"""Synthetic drives (vpr.synthetic_drives): a route along the streets, its panoramas in route order with
`seq`, and dash-cam drives along it at 0.5×, 1× and 2× the gallery's spacing. Rendered tiny here."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from vpr.datasets import read_panorama_metadata
from vpr.errors import InputError
from vpr.geo import haversine_m
from vpr.synthetic import PANO_SPACING_M, PITCH_M
from vpr.synthetic_drives import LANE_M, route_points, write_drives

SHORT = ((-1, 0), (1, 0), (1, 1))  # 2 blocks east, 1 north: 13 panoramas


def rows(path) -> list[dict]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_route_points_follow_the_street_centre_lines_at_the_spacing():
    points, direction = route_points(PANO_SPACING_M, route=SHORT)
    assert len(points) == 3 * 4 + 1
    steps = np.hypot(*np.diff(points, axis=0).T)
    assert np.allclose(steps, PANO_SPACING_M)
    on_street = np.isclose(points % PITCH_M, 0).any(axis=1)  # x or y on a centre line
    assert on_street.all()
    assert np.allclose(direction[:8], [1, 0]) and np.allclose(direction[9:], [0, 1])


def test_a_route_leaves_no_street_and_never_runs_diagonally():
    with pytest.raises(InputError) as refused:
        route_points(PANO_SPACING_M, route=((0, 0), (1, 1)))
    assert refused.value.field == "route"


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    root = tmp_path_factory.mktemp("drives")
    return write_drives("turin", root, seed=31, pano_height=32, frame_size=(32, 24), route=SHORT)


def test_the_panoramas_carry_their_order_along_the_route(drives):
    records = read_panorama_metadata(drives["panoramas_csv"], "drives")
    assert [r.seq for r in records] == list(range(13))
    lat, lng = np.array([r.lat for r in records]), np.array([r.lng for r in records])
    gaps = haversine_m(lat[:-1], lng[:-1], lat[1:], lng[1:])
    assert np.allclose(gaps, PANO_SPACING_M, atol=0.2)  # neighbours in `seq` are neighbours on the street


@pytest.mark.parametrize(("speed", "frames"), [("0.5x", 24), ("1x", 12), ("2x", 6)])
def test_drives_run_along_the_route_at_their_speed(drives, speed, frames):
    drive = rows(drives["drives"][speed])
    assert [int(r["frame"]) for r in drive] == list(range(len(drive)))
    places = np.array([int(r["place"]) for r in drive])
    assert len(drive) == frames  # from 0.3 of a spacing past the first panorama to the route's end
    assert (np.diff(places) >= 0).all()  # along the streets, never nearest-centre first
    factor = float(speed[:-1])
    assert np.isclose((places[-1] - places[0]) / (len(drive) - 1), factor, atol=0.25)
    pano = rows(drives["panoramas_csv"])
    first = pano[int(drive[0]["place"])]
    offset = haversine_m(float(first["lat"]), float(first["lng"]), float(drive[0]["lat"]), float(drive[0]["lng"]))
    assert LANE_M - 0.2 <= offset <= np.hypot(LANE_M, PANO_SPACING_M / 2) + 0.2  # in its lane, near its place


def test_a_gallery_built_from_the_route_is_ordered_along_it(drives, tmp_path, model):
    """The panoramas' `seq` survives cropping and the build: the sequence search's places are the route's."""
    from vpr.api import VPR
    from vpr.embedding import Embedder
    from vpr.panorama import PanoramaConfig
    from vpr.sequence_gallery import gallery_order

    api = VPR(tmp_path / "store", progress=False, embedder=Embedder(model))
    api.build("route", panoramas=drives["panoramas_csv"], config=PanoramaConfig(width=64, band_height=16, crop_count=4))
    gallery = api.store.open("route")
    order = gallery_order(gallery)
    assert order.ordered_by == "seq" and order.places == 13
    pano_seq = {r["pano_id"]: int(r["seq"]) for r in rows(drives["panoramas_csv"])}
    crops = gallery.items.column("pano_id").to_pylist()
    assert [pano_seq[p] for p in crops] == order.place_of.tolist()
