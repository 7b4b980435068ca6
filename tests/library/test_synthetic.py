"""The synthetic city: determinism, camera conventions, query placement, files written."""

import csv
import hashlib
import math

import numpy as np
import pytest
from PIL import Image

from vpr.errors import InputError
from vpr.geo import haversine_m, lat_lng_to_offset
from vpr.synthetic import (
    DEMO_CITIES,
    PANO_SPACING_M,
    PITCH_M,
    STREET_M,
    QueryDefaults,
    SyntheticCity,
    write_city,
    write_queries,
)


@pytest.fixture(scope="module")
def turin():
    return SyntheticCity.demo("turin")


def pano_pixel(pano, azimuth_rel_deg, elev_deg):
    """The pixel of an equirectangular image nearest a direction relative to its heading."""
    h, w = pano.shape[:2]
    x = int(round((azimuth_rel_deg + 180.0) / 360.0 * w - 0.5)) % w
    y = int(np.clip(round((90.0 - elev_deg) / 180.0 * h - 0.5), 0, h - 1))
    return pano[y, x].astype(int)


def test_same_seed_same_bytes_other_city_differs(turin):
    again = SyntheticCity.demo("turin")
    a = turin.render_perspective(10.0, 3.0, 40.0, 70.0, 160, 120)
    assert np.array_equal(a, again.render_perspective(10.0, 3.0, 40.0, 70.0, 160, 120))
    assert np.array_equal(
        turin.render_panorama(0, 20, 5.0, True, 128, 256), again.render_panorama(0, 20, 5.0, True, 128, 256)
    )
    other = SyntheticCity.demo("milan").render_perspective(10.0, 3.0, 40.0, 70.0, 160, 120)
    assert np.abs(a.astype(int) - other).mean() > 10
    assert a.dtype == np.uint8 and a.shape == (120, 160, 3)


def test_facade_hits_follow_compass(turin):
    # 3 m south of an east-west street's centre line, mid-block: facades 10 m north and 4 m south.
    hits = turin.facade_hits(PITCH_M / 2, -3.0, [0.0, 180.0, 90.0, 270.0])
    assert hits["distance"][:2] == pytest.approx([STREET_M / 2 + 3, STREET_M / 2 - 3])
    assert np.all(hits["distance"][2:] > 100)  # down the street


def test_north_facade_is_at_azimuth_zero():
    # Two seeds share the ground but not the buildings: where the two panoramas agree is ground.
    east, north, h, w = PITCH_M / 2, -3.0, 720, 1440
    a, b = (
        SyntheticCity("turin", *DEMO_CITIES["turin"], seed=s).render_panorama(east, north, 0.0, False, h, w)
        for s in (0, 1)
    )
    boundary = {0.0: -math.degrees(math.atan(2.5 / 10.0)), 180.0: -math.degrees(math.atan(2.5 / 4.0))}
    for azimuth, edge in boundary.items():
        for elev in np.arange(edge - 8, edge - 1, 0.5):  # below the facade's foot: ground in both
            assert np.array_equal(pano_pixel(a, azimuth, elev), pano_pixel(b, azimuth, elev))
        differs = [
            np.abs(pano_pixel(a, azimuth, e) - pano_pixel(b, azimuth, e)).max() > 4
            for e in np.arange(edge + 1, edge + 8, 0.5)
        ]
        assert np.mean(differs) > 0.5


def test_heading_rotates_columns(turin):
    h, w = 180, 360
    a = turin.render_panorama(13.5, 0.0, 0.0, False, h, w)
    b = turin.render_panorama(13.5, 0.0, 90.0, False, h, w)
    assert np.mean(np.abs(np.roll(a, -w // 4, axis=1).astype(int) - b) > 8) < 0.01


def test_perspective_agrees_with_panorama(turin):
    east, north, heading, fov, w, h = 13.5 * 3, 2.0, 37.0, 60.0, 321, 241
    photo = turin.render_perspective(east, north, heading, fov, w, h)
    ph, pw = 1024, 2048
    pano = turin.render_panorama(east, north, heading - 0.5 / pw * 360.0, False, ph, pw)  # column pw/2 faces 37°
    tf = math.tan(math.radians(fov) / 2)
    assert (
        np.abs(photo[h // 2, w // 2].astype(int) - pano[ph // 2, pw // 2]).max() <= 12
        or np.abs(photo[h // 2, w // 2].astype(int) - pano[ph // 2 - 1, pw // 2]).max() <= 12
    )
    close = []
    for v in range(5, h, 15):
        for u in range(5, w, 15):
            a = ((u + 0.5) / w * 2 - 1) * tf
            b = (1 - (v + 0.5) / h * 2) * tf * h / w
            azimuth = math.degrees(math.atan(a))
            elev = math.degrees(math.atan2(b, math.hypot(1, a)))
            close.append(np.abs(photo[v, u].astype(int) - pano_pixel(pano, azimuth, elev)).max() <= 14)
    assert np.mean(close) > 0.85


def test_band_is_the_middle_of_the_panorama(turin):
    full = turin.render_panorama(0.0, 27.0, 12.0, False, 224, 448)
    band = turin.render_band(0.0, 27.0, 12.0, False, 224, 448, band_rows=64)
    assert band.shape == (64, 448, 3) and np.array_equal(band, full[80:144])
    cheap = turin.render_panorama(0.0, 27.0, 12.0, False, 224, 448, band_rows=64)
    assert cheap.shape == full.shape and np.array_equal(cheap[80:144], band)


def test_piazzas_are_open_and_not_buildings(turin):
    blk = int(np.flatnonzero(turin._piazza)[0])
    i, j = turin._blk_ij[blk]
    middle = (i + 0.5) * PITCH_M, (j + 0.5) * PITCH_M
    assert not turin.inside_building(*middle)
    street = middle[0], j * PITCH_M  # on the street south of the piazza, looking north across it
    assert turin.facade_hits(*street, [0.0])["distance"][0] > PITCH_M
    i, j = turin._blk_ij[np.flatnonzero(~turin._piazza)[0]]
    assert turin.inside_building((i + 0.5) * PITCH_M, (j + 0.5) * PITCH_M)


def test_pano_positions_on_streets_and_spaced(turin):
    pts = turin.pano_positions(60)
    assert np.array_equal(pts, turin.pano_positions(60)) and pts.shape == (60, 2)
    on_line = np.minimum(
        np.abs(pts[:, 0] / PITCH_M - np.round(pts[:, 0] / PITCH_M)),
        np.abs(pts[:, 1] / PITCH_M - np.round(pts[:, 1] / PITCH_M)),
    )
    assert np.allclose(on_line, 0)
    dist = np.hypot(*(pts[:, None] - pts[None]).transpose(2, 0, 1))
    np.fill_diagonal(dist, np.inf)
    assert np.allclose(dist.min(1), PANO_SPACING_M)


def test_queries_near_panoramas_on_streets(turin):
    panos = turin.pano_positions(30)
    defaults = QueryDefaults()
    queries = turin.sample_queries(panos, 45, defaults)
    for q in queries:
        nearest = np.hypot(panos[:, 0] - q["east"], panos[:, 1] - q["north"]).min()
        assert defaults.min_offset_m <= nearest <= defaults.max_offset_m
        assert not turin.inside_building(q["east"], q["north"])
        assert defaults.min_fov_deg <= q["fov_deg"] <= defaults.max_fov_deg
        assert 0 <= q["heading"] < 360
    assert sum(q["night"] for q in queries) == 15
    assert queries == turin.sample_queries(panos, 45, defaults)


def test_pois(turin):
    pois = turin.pois()
    assert {"metro"} < {p["kind"] for p in pois}
    assert len({p["name"] for p in pois}) == len(pois)
    east, north = lat_lng_to_offset(turin.lat, turin.lng, [p["lat"] for p in pois], [p["lng"] for p in pois])
    assert np.all(np.abs(east) < 300) and np.all(np.abs(north) < 300)
    assert not np.any(turin.inside_building(east, north))


def test_write_city_tiny(tmp_path):
    seen = []
    paths = write_city(
        "rome",
        tmp_path,
        n_panoramas=4,
        n_queries=3,
        seed=2,
        pano_height=64,
        query_defaults=QueryDefaults(width=96, height=72),
        progress=lambda d, t: seen.append((d, t)),
    )
    assert seen[-1] == (7, 7)
    with open(paths["panoramas_csv"]) as f:
        panos = list(csv.DictReader(f))
    assert list(panos[0]) == ["pano_id", "path", "lat", "lng", "date", "city", "heading"] and len(panos) == 4
    assert Image.open(tmp_path / panos[0]["path"]).size == (128, 64)
    assert panos[0]["city"] == "rome" and len(panos[0]["date"]) == 7 and len(panos[0]["lat"].split(".")[1]) == 7
    with open(paths["queries_csv"]) as f:
        queries = list(csv.DictReader(f))
    assert list(queries[0]) == ["path", "lat", "lng", "city", "heading", "fov_deg", "night", "offset_m"]
    assert len(queries) == 3 and Image.open(tmp_path / queries[0]["path"]).size == (96, 72)
    pano_ll = np.array([[float(p["lat"]), float(p["lng"])] for p in panos])
    for q in queries:
        d = haversine_m(float(q["lat"]), float(q["lng"]), pano_ll[:, 0], pano_ll[:, 1]).min()
        assert 3.0 <= d <= 15.0 and float(q["offset_m"]) == pytest.approx(d, abs=0.01)
    with open(paths["pois_csv"]) as f:
        assert next(csv.reader(f)) == ["name", "lat", "lng", "kind"]


def test_default_style_renders_as_before(turin):
    # SHA-256 of these renders at main 3085bc2, before the repetitive style: the demo cities' images (and so
    # their galleries and every figure measured on them) must not change when the renderer gains options.
    digest = hashlib.sha256()
    for night in (False, True):
        digest.update(turin.render_panorama(13.5, 0.0, 33.0, night, 128, 256).tobytes())
        digest.update(turin.render_perspective(30.0, 2.0, 120.0, 70.0, 160, 120, night=night).tobytes())
    assert digest.hexdigest() == "f015896f504fae7b6f534118f3c834d7b8432b0813468d6d969deac978ee593f"


def facade_view(city, east, north):
    """A narrow day photo of the facade north of an east-west street, so nothing far away is in view."""
    return city.render_perspective(east, north, 0.0, 50.0, 160, 120).astype(int)


def shapes(photo):
    """Where a pixel has the colour of the one above it: the outline of the materials, blind to the wall paint
    (a flat-shaded facade pixel and its neighbour in the same column share fog and light)."""
    return np.all(photo[1:] == photo[:-1], axis=2)


def test_repetitive_style_repeats_facades_across_blocks():
    # Same spot within a block, two blocks east and two blocks north: in the repetitive style the facades have
    # exactly the same shapes and differ only in each block's paint; in the default style the shapes differ.
    spots = [(PITCH_M / 2 + 3.0, 1.0), (PITCH_M / 2 + 3.0 + 2 * PITCH_M, 1.0), (PITCH_M / 2 + 3.0, 1.0 + 2 * PITCH_M)]
    for style in ("repetitive", "default"):
        city = SyntheticCity("suite-repetitive", 44.4949, 11.3426, seed=23, style=style)
        assert city.inside_building(*np.array([(e, n + STREET_M) for e, n in spots]).T).all()  # no piazza in view
        first, *others = (facade_view(city, e, n) for e, n in spots)
        for other in others:
            agree = np.mean(shapes(first) == shapes(other))
            if style == "repetitive":
                assert agree == 1.0 and np.abs(first - other).mean() > 2.0  # same outlines, another tint
            else:
                assert agree < 0.97
    # Within a block the two modules alternate: 10 m further along, the facade is the other module.
    repetitive = SyntheticCity("suite-repetitive", 44.4949, 11.3426, seed=23, style="repetitive")
    east, north = spots[0]
    a, b = facade_view(repetitive, east, north), facade_view(repetitive, east + 10.0, north)
    assert np.mean(shapes(a) == shapes(b)) < 0.97 and np.abs(a - b).mean() > 10.0


def test_unknown_style_is_refused():
    with pytest.raises(InputError, match="style"):
        SyntheticCity("x", 45.0, 7.0, style="gothic")


def test_several_query_sets_for_one_gallery(tmp_path):
    city = SyntheticCity("suite-synthetic", 44.4949, 11.3426, seed=23)
    panos = city.pano_positions(5)
    day = write_queries(city, tmp_path, panos, 3, QueryDefaults(night_fraction=0.0, width=64, height=48), stem="day")
    night = write_queries(
        city, tmp_path, panos, 3, QueryDefaults(night_fraction=1.0, width=64, height=48), stem="night"
    )
    rows = {}
    for name, path in (("day", day), ("night", night)):
        with open(path) as f:
            rows[name] = list(csv.DictReader(f))
        assert all((tmp_path / r["path"]).exists() and r["path"].startswith(f"{name}/") for r in rows[name])
    assert [r["night"] for r in rows["day"]] == ["0"] * 3 and [r["night"] for r in rows["night"]] == ["1"] * 3
    # The sampler is keyed by the city: the night set stands where the day set stands (a paired comparison).
    assert [(r["lat"], r["lng"], r["heading"]) for r in rows["day"]] == [
        (r["lat"], r["lng"], r["heading"]) for r in rows["night"]
    ]
