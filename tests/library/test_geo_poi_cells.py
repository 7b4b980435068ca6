import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vpr.errors import InputError
from vpr.gallery.cells import GeoCells
from vpr.gallery.merge import merge_top_k
from vpr.geo import check_lat_lng, convex_hull, haversine_m, lat_lng_to_offset, offset_to_lat_lng
from vpr.poi import read_pois


def test_haversine_known_distance():
    # Turin Porta Nuova to Milan Centrale is about 126 km as the crow flies.
    assert haversine_m(45.0621, 7.6784, 45.4861, 9.2042) == pytest.approx(126_000, rel=0.02)
    assert haversine_m(0, 0, 0.0001, 0) == pytest.approx(11.12, abs=0.01)


def test_offsets_round_trip():
    lat, lng = offset_to_lat_lng(45.07, 7.68, 300.0, -200.0)
    east, north = lat_lng_to_offset(45.07, 7.68, lat, lng)
    assert (east, north) == pytest.approx((300.0, -200.0))
    assert haversine_m(45.07, 7.68, lat, lng) == pytest.approx(np.hypot(300, 200), rel=1e-3)


def test_lat_lng_validation_names_the_field():
    with pytest.raises(InputError, match="field 'lng'.*out of range"):
        check_lat_lng(10, 181)
    with pytest.raises(InputError, match="field 'lat'.*not a number"):
        check_lat_lng("north", 7)


def test_the_hull_of_a_square_with_points_inside_is_its_corners_counterclockwise():
    lat = [45.0, 45.0, 45.01, 45.01, 45.005, 45.002, 45.0]  # the corners, two inside, one on an edge
    lng = [7.6, 7.61, 7.61, 7.6, 7.605, 7.608, 7.605]
    hull = convex_hull(lat, lng)
    assert hull["type"] == "Polygon"
    [ring] = hull["coordinates"]
    assert ring[0] == ring[-1] and len(ring) == 5  # closed, 4 vertices: no inner or edge point
    assert {tuple(v) for v in ring} == {(7.6, 45.0), (7.61, 45.0), (7.61, 45.01), (7.6, 45.01)}  # [lng, lat]
    assert _signed_area(ring) > 0  # counterclockwise, as RFC 7946 wants an exterior ring


def _signed_area(ring) -> float:
    x, y = np.asarray(ring).T
    return float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]) / 2)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(3, 400))
def test_every_point_lies_inside_the_hull_and_every_vertex_is_a_point(seed, n):
    rng = np.random.default_rng(seed)
    lat, lng = offset_to_lat_lng(45.07, 7.68, rng.normal(0, 800, n), rng.normal(0, 500, n))
    hull = convex_hull(lat, lng)
    assert hull["type"] == "Polygon"
    ring = np.asarray(hull["coordinates"][0])
    assert 3 <= len(ring) - 1 <= n
    points = np.column_stack([lng, lat])
    assert {tuple(v) for v in ring} <= {tuple(p) for p in points}
    # left of (or on) every edge of a counterclockwise ring: inside
    for a, b in zip(ring[:-1], ring[1:]):
        cross = (b[0] - a[0]) * (points[:, 1] - a[1]) - (b[1] - a[1]) * (points[:, 0] - a[0])
        assert cross.min() >= -1e-12
    assert _signed_area(ring) > 0


def test_degenerate_hulls_are_a_point_a_segment_or_nothing():
    assert convex_hull([], []) is None
    assert convex_hull([np.nan], [7.6]) is None
    assert convex_hull([45.0], [7.6]) == {"type": "Point", "coordinates": [7.6, 45.0]}
    assert convex_hull([45.0] * 3, [7.6] * 3) == {"type": "Point", "coordinates": [7.6, 45.0]}  # one panorama's crops
    two = convex_hull([45.01, 45.0, 45.01], [7.61, 7.6, 7.61])
    assert two == {"type": "LineString", "coordinates": [[7.6, 45.0], [7.61, 45.01]]}
    # a street: all on one line, the ends whatever the order
    t = np.random.default_rng(1).permutation(np.linspace(0, 1, 50))
    street = convex_hull(45.0 + 0.01 * t, 7.6 + 0.02 * t)
    assert street["type"] == "LineString"
    assert np.allclose(street["coordinates"], [[7.6, 45.0], [7.62, 45.01]])
    # a NaN coordinate is left out, not drawn
    assert convex_hull([45.0, np.nan, 45.01, 45.0], [7.6, 7.7, 7.6, 7.61])["type"] == "Polygon"


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), radius=st.floats(1.0, 3000.0), cell=st.floats(20.0, 800.0))
def test_cells_select_exactly_the_items_in_the_circle(seed, radius, cell):
    rng = np.random.default_rng(seed)
    lat, lng = offset_to_lat_lng(45.07, 7.68, rng.uniform(-2000, 2000, 500), rng.uniform(-2000, 2000, 500))
    cells = GeoCells(lat, lng, cell_size_m=cell)
    center = offset_to_lat_lng(45.07, 7.68, *rng.uniform(-2500, 2500, 2))
    expected = np.nonzero(haversine_m(center[0], center[1], lat, lng) <= radius)[0]
    assert cells.within(float(center[0]), float(center[1]), radius).tolist() == expected.tolist()


def test_cells_of_an_empty_gallery():
    assert GeoCells(np.zeros(0), np.zeros(0)).within(45, 7, 100).tolist() == []


def test_nearest_poi_and_metro_label(tmp_path):
    path = tmp_path / "pois.csv"
    path.write_text("name,lat,lng,kind\nPorta Nuova,45.0621,7.6784,metro\nPorta Susa,45.0717,7.6650,metro\n")
    pois = read_pois(path)
    nearest = pois.nearest(45.0700, 7.6780)
    assert nearest.name == "Porta Nuova" and nearest.kind == "metro"
    assert nearest.distance_m == pytest.approx(haversine_m(45.07, 7.678, 45.0621, 7.6784), rel=1e-9)
    assert nearest.label == f"Porta Nuova a {nearest.distance_m / 1000:.2f} Km"


def test_bad_poi_rows(tmp_path):
    path = tmp_path / "pois.csv"
    path.write_text("name,lat,lng,kind\nA,45,7,metro\nB,45,700,metro\n")
    with pytest.raises(InputError, match=r"pois.csv:3: field 'lng'"):
        read_pois(path)
    path.write_text("title,lat,lng\n")
    with pytest.raises(InputError, match="missing column"):
        read_pois(path)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.lists(st.floats(0, 4), max_size=12), min_size=1, max_size=4), st.integers(1, 15))
def test_merge_top_k_equals_sorting_the_union(lists, k):
    ranked = [sorted((d, shard, i) for i, d in enumerate(values)) for shard, values in enumerate(lists)]
    union = sorted(hit for hits in ranked for hit in hits)
    assert [h[0] for h in merge_top_k(ranked, k)] == [h[0] for h in union[:k]]
