"""A deterministic procedural city: geo-tagged street panoramas and query photos for demos, tests, benchmarks.

The world is a grid of square blocks (some left open as piazzas) in a local metric frame (x east, y north,
z up) around a real lat/lng, with street centre lines at multiples of PITCH_M. Every block face is split into
buildings whose look is drawn from an RNG keyed by (city, seed, block, face, segment), so the world never
depends on what was rendered before. With style="repetitive", every block face is instead a row of equal
buildings drawn from the same two facade modules city-wide, only the wall paint varying per block (REPEAT_*):
the hard case, where wrong places share many local matches. Panoramas and perspective photos share one column
ray caster: with pitch 0, each image column is a horizontal ray and a pixel's height on the facade it hits is
`camera height + T(row) * D(column)` for both cameras, which keeps the two physically consistent.

Conventions (shared with vpr.panorama): heading h looks along (sin h, cos h) in (east, north); panorama column x
looks at azimuth `heading + (x + 0.5) / W * 360 - 180`, row y at elevation `90 - (y + 0.5) / H * 180`.
"""

from __future__ import annotations

import csv
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from vpr.errors import InputError, NotFoundError
from vpr.geo import haversine_m, offset_to_lat_lng

DEMO_CITIES: dict[str, tuple[float, float]] = {
    "turin": (45.0703, 7.6869),
    "milan": (45.4642, 9.1900),
    "rome": (41.8933, 12.4829),
}

BLOCK_M, STREET_M = 40.0, 14.0
PITCH_M = BLOCK_M + STREET_M  # street centre lines at x, y = k * PITCH_M
ROAD_HALF_M = 4.0  # carriageway half width; sidewalk from there to the facade
CAMERA_HEIGHT_M = 2.5
PANO_SPACING_M = PITCH_M / 4
GRID_BLOCKS = 12  # blocks per side, centred on the origin
PIAZZA_FRACTION = 0.1  # blocks left open
MAX_RANGE_M = 240.0  # fog hides what is farther
LAMP_U_M, LAMP_LAT_M, POLE_H_M = (10.0, 30.0), 4.6, 6.0
Z_RES, Z_MAX_M = 16, 56  # vertical profile samples per metre, tallest building
_QN = Z_RES * Z_MAX_M + 1
_KSEG = 5  # most buildings on one block face
_ROWS_PER_CHUNK = 48  # keeps the per-pixel temporaries in cache
STYLES = ("default", "repetitive")
# The repetitive style: every block face is REPEAT_SEGMENTS equal buildings alternating between REPEAT_MODULES
# facade modules, the same ones all over the city (window grids, shops, signs, heights; lamps are regular anyway),
# so wrong places share many local matches and only large-scale cues tell places apart: each block's wall paint
# (every RGB channel scaled by 1 ± REPEAT_BLOCK_TINT), piazzas, the sun's side. Without the tint, the global
# descriptor is as lost as the local matches (bench/suite_synthetic.py measured both at about 0.1-0.15 R@1), and
# re-ranking could not be shown overriding a right global answer.
REPEAT_SEGMENTS, REPEAT_MODULES, REPEAT_BLOCK_TINT = 4, 2, 0.3

# Vertical zones of a facade (a function of height only); the column class (window, shutter, shop...) then
# decides each zone's material, so a pixel costs one profile lookup and one colour lookup.
(
    Z_GROUND,
    Z_WALL,
    Z_GLASS,
    Z_GLASS_TOP,
    Z_GLASS_BAR,
    Z_SILL,
    Z_STRING,
    Z_BALC,
    Z_CORNICE,
    Z_GF,
    Z_PLINTH,
    Z_SHOP,
    Z_SHOP_BAR,
    Z_AWNING,
    Z_SIGN,
    Z_TXT_T,
    Z_TXT_M,
    Z_TXT_B,
    Z_SKY,
) = range(19)
_NZ = 19
_NCODE = 4 * _NZ  # code = zone + NZ * (pattern bit + 2 * lit)
(
    M_WALL,
    M_WALL_ALT,
    M_GLASS,
    M_GLASS_DARK,
    M_SURROUND,
    M_SHUTTER,
    M_PILASTER,
    M_STRING,
    M_BALCONY,
    M_CORNICE,
    M_EDGE,
    M_GF_WALL,
    M_GF_MORTAR,
    M_PLINTH,
    M_SHOP_GLASS,
    M_FRAME,
    M_DOOR,
    M_SIGN,
    M_INK,
    M_AWN_A,
    M_AWN_B,
    M_LIT,
) = range(22)
_NMAT = 22
U_WALL, U_WIN, U_MULL, U_SURR, U_SHUT, U_PIL, U_EDGE = range(7)
G_PIER, G_GLASS_A, G_GLASS_B, G_FRAME, G_DOOR = range(5)
_GLYPHS = ((), ("t", "m", "b"), ("t", "b"), ("t", "m"), ("m", "b"), ("t",))  # sign-letter column strokes
P_PLAIN, P_GROOVE, P_BANDS, P_VSTRIPES, P_CHECKER, P_GRID = range(6)
G_ASPHALT, G_SIDEWALK, G_KERB, G_MARK = range(4)
_GROUND_RGB = np.array([[0.29, 0.29, 0.31], [0.62, 0.59, 0.54], [0.50, 0.50, 0.48], [0.88, 0.88, 0.84]], np.float32)
_NIGHT_LEVELS = 16


def _material_table() -> np.ndarray:
    """MAT[u_class, gf_class, glyph, code] -> material; pure logic, built once."""
    table = np.zeros((7, 5, len(_GLYPHS), _NCODE), np.uint8)
    for u in range(7):
        wallish = {U_PIL: M_PILASTER, U_EDGE: M_EDGE}.get(u, M_WALL)
        gwall = M_EDGE if u == U_EDGE else M_GF_WALL
        opening = u in (U_WIN, U_MULL, U_SURR)
        for g in range(5):
            shop = gwall if u == U_EDGE or g == G_PIER else {G_DOOR: M_DOOR, G_FRAME: M_FRAME}.get(g, M_SHOP_GLASS)
            for k, strokes in enumerate(_GLYPHS):
                sign = M_EDGE if u == U_EDGE else M_SIGN
                m = {
                    Z_WALL: wallish,
                    Z_CORNICE: M_CORNICE,
                    Z_GF: gwall,
                    Z_SIGN: sign,
                    Z_STRING: M_EDGE if u == U_EDGE else M_STRING,
                    Z_GLASS: {U_WIN: M_GLASS, U_MULL: M_SURROUND, U_SURR: M_SURROUND, U_SHUT: M_SHUTTER}.get(
                        u, wallish
                    ),
                    Z_SILL: M_SURROUND if opening else wallish,
                    Z_BALC: M_BALCONY if opening or u == U_SHUT else wallish,
                    Z_PLINTH: gwall if u == U_EDGE else (M_DOOR if g == G_DOOR else M_PLINTH),
                    Z_SHOP: shop,
                    Z_SHOP_BAR: M_FRAME if shop in (M_SHOP_GLASS, M_DOOR) else shop,
                    Z_AWNING: shop if shop == gwall else (M_AWN_B if g == G_GLASS_B else M_AWN_A),
                }
                m[Z_GLASS_TOP] = M_GLASS_DARK if u == U_WIN else m[Z_GLASS]
                m[Z_GLASS_BAR] = M_SURROUND if u == U_WIN else m[Z_GLASS]
                for zone, band in ((Z_TXT_T, "t"), (Z_TXT_M, "m"), (Z_TXT_B, "b")):
                    m[zone] = M_INK if band in strokes and sign == M_SIGN else sign
                for zone, mat in m.items():
                    lit = M_LIT if zone in (Z_GLASS, Z_GLASS_TOP) and u == U_WIN else mat
                    table[u, g, k, zone + np.array([0, 2]) * _NZ] = mat, lit
                    alt = M_GF_MORTAR if mat == M_GF_WALL else mat  # rustication; upper walls get their pattern later
                    table[u, g, k, zone + np.array([1, 3]) * _NZ] = alt, lit if lit == M_LIT else alt
    return table


_MAT = _material_table()


def _hsv(h, s, v) -> np.ndarray:
    """Vectorised HSV -> RGB in [0, 1]; the last axis of the result is the channel."""
    h, s, v = (np.asarray(a, np.float64) for a in (h, s, v))
    k = (np.array([5.0, 3.0, 1.0]) + h[..., None] * 6) % 6
    return v[..., None] - v[..., None] * s[..., None] * np.clip(np.minimum(k, 4 - k), 0, 1)


def _to_u8(rgb) -> np.ndarray:
    return np.clip(np.asarray(rgb) * 255 + 0.5, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class QueryDefaults:
    """How query photos are drawn: distance to the nearest panorama, field of view, night share, size."""

    min_offset_m: float = 3.0
    max_offset_m: float = 15.0
    min_fov_deg: float = 60.0
    max_fov_deg: float = 90.0
    night_fraction: float = 1 / 3
    width: int = 640
    height: int = 480
    max_lateral_m: float = 3.5  # queries stand on the carriageway, never inside a building


class SyntheticCity:
    """The block grid and every building's parameters; renders panoramas and perspective photos."""

    def __init__(self, name: str, lat: float, lng: float, seed: int = 0, style: str = "default"):
        if style not in STYLES:
            raise InputError(f"unknown style {style!r}; known: {', '.join(STYLES)}", field="style")
        self.name, self.lat, self.lng, self.seed, self.style = name, float(lat), float(lng), int(seed), style
        self._key = [zlib.crc32(name.encode()), self.seed]
        rng = np.random.default_rng(self._key)
        sun = rng.uniform(0, 2 * math.pi)
        normals = np.array([[0, -1], [1, 0], [0, 1], [-1, 0]], np.float64)  # faces S, E, N, W
        self._face_shade = (0.58 + 0.42 * np.maximum(0, normals @ [math.sin(sun), math.cos(sun)])).astype(np.float32)
        lo = -GRID_BLOCKS // 2
        bi, bj = np.meshgrid(np.arange(lo, lo + GRID_BLOCKS), np.arange(lo, lo + GRID_BLOCKS), indexing="ij")
        self._blk_ij = np.stack([bi.ravel(), bj.ravel()], 1)
        self._x0 = self._blk_ij[:, 0] * PITCH_M + STREET_M / 2
        self._y0 = self._blk_ij[:, 1] * PITCH_M + STREET_M / 2
        # Some blocks are open piazzas: views across them are landmarks that no street corner shares.
        self._piazza = np.random.default_rng([*self._key, 1]).random(len(self._blk_ij)) < PIAZZA_FRACTION
        self._build_buildings()
        self._build_lamps()

    @classmethod
    def demo(cls, name: str, seed: int = 0) -> SyntheticCity:
        if name not in DEMO_CITIES:
            raise NotFoundError(f"unknown demo city {name!r}; known: {', '.join(DEMO_CITIES)}", field="city")
        return cls(name, *DEMO_CITIES[name], seed=seed)

    # ---------------------------------------------------------------- world
    def _build_buildings(self):
        nb = len(self._blk_ij) * 4 * _KSEG
        cuts = np.full((len(self._blk_ij), 4, _KSEG + 1), np.inf)
        draws = np.zeros((nb + 1, 80))
        # What hashed details (sign letters, lit windows) are keyed by: the building, or its module when repetitive.
        self._look = np.arange(nb + 1)
        repetitive = self.style == "repetitive"
        modules = np.random.default_rng([*self._key, 21]).random((REPEAT_MODULES, 80))
        for blk, (i, j) in enumerate(self._blk_ij):
            for face in range(4):
                base = [*self._key, int(i) + 1000, int(j) + 1000, face]
                if repetitive:
                    n, widths = REPEAT_SEGMENTS, np.full(REPEAT_SEGMENTS, BLOCK_M / REPEAT_SEGMENTS)
                else:
                    n = int(np.random.default_rng(base).integers(2, _KSEG + 1))
                    widths = 6.0 + (BLOCK_M - 6.0 * n) * np.random.default_rng(base + [99]).dirichlet(np.ones(n))
                cuts[blk, face, : n + 1] = np.concatenate([[0.0], np.cumsum(widths)])
                cuts[blk, face, n] = BLOCK_M
                for seg in range(n):
                    k = (blk * 4 + face) * _KSEG + seg
                    if repetitive:
                        draws[k], self._look[k] = modules[seg % REPEAT_MODULES], seg % REPEAT_MODULES
                    else:
                        draws[k] = np.random.default_rng(base + [seg]).random(80)
        self._cuts = cuts
        r = iter(draws.T)
        u = lambda lo=0.0, hi=1.0: lo + (hi - lo) * next(r)  # noqa: E731  (one fresh uniform per building)
        b = {
            "start": np.append(cuts[:, :, :_KSEG].ravel(), 0.0),
            "width": np.append(np.diff(np.where(np.isinf(cuts), BLOCK_M, cuts), axis=2).ravel(), 1.0),
        }

        # A skyline of low, middling and tall buildings: the sky line is a strong cue for a global descriptor.
        b["floors"] = np.choose(
            np.searchsorted([0.2, 0.8], u()), [np.floor(u(1, 3)), np.floor(u(3, 8)), np.floor(u(8, 12))]
        )
        b["fh"], b["gf"] = u(2.9, 3.8), u(3.6, 5.0)
        b["height"] = b["gf"] + b["floors"] * b["fh"] + u(0.4, 1.6)
        b["ws"] = u(1.8, 4.2)
        b["ww"] = np.minimum(b["ws"] * u(0.3, 0.6), b["ws"] - 0.6)
        b["sill"], b["wh"] = u(0.2, 0.32), u(0.42, 0.67)
        b["sur"] = np.where(u() < 0.6, u(0.06, 0.2), 0.0)
        b["shutters"], b["pilasters"], b["string"], b["mullion"] = u() < 0.45, u() < 0.3, u() < 0.5, u() < 0.5
        b["balcony"], b["bal_every"] = u() < 0.35, 1 + (u() < 0.5)
        # Wall pattern: its height bit lives in the profile, its width bit in the column classes.
        b["pattern"] = np.searchsorted([0.1, 0.3, 0.45, 0.65, 0.8], u(), side="right")
        b["pattern_p"] = np.choose(
            b["pattern"], [np.ones(nb + 1), u(0.3, 0.6), u(0.8, 1.6), u(0.4, 1.2), u(0.4, 1.0), u(0.6, 1.5)]
        )
        b["rustic"], b["shop_w"], b["door_at"] = u() < 0.4, u(3.0, 6.0), u(0.25, 0.75)
        b["sign"], b["awning"] = u() < 0.75, u() < 0.45
        b["lit_frac"], b["shop_lit"], b["sign_lit"] = u(0.12, 0.57), u() < 0.6, u() < 0.5
        self._b = b
        pick = lambda p, a, b: np.where((u() < p)[:, None], a, b)  # noqa: E731
        wall = _hsv(u(), u(0.08, 0.63), u(0.5, 0.95))
        light, dark = _hsv(u(), u(0, 0.08), u(0.82, 0.95)), _hsv(u(), u(0.4, 0.8), u(0.12, 0.45))
        glass = _hsv(u(0.5, 0.7), u(0.15, 0.5), u(0.12, 0.35))
        gf_wall = pick(0.5, wall * 0.72, _hsv(u(), 0.25, u(0.35, 0.75)))
        vivid = [_hsv(u(), u(0.55, 0.95), u(0.55, 0.95)) for _ in range(3)]
        shutter_hue = np.array([0.33, 0.08, 0.0, 0.58, 0.12])[(u() * 5).astype(int)]  # green, brown, red, blue, ochre
        colours = {
            M_WALL: wall,
            M_GLASS: glass,
            M_GLASS_DARK: glass * 0.55,
            M_CORNICE: np.minimum(wall * 1.15, 1),
            M_WALL_ALT: np.where(
                (b["pattern"] == P_GROOVE)[:, None],
                wall * 0.68,
                pick(0.5, wall * u(0.55, 0.8)[:, None], _hsv(u(), u(0.1, 0.6), u(0.4, 0.9))),
            ),
            M_SURROUND: pick(0.35, wall * 0.8, light),
            M_SHUTTER: _hsv(shutter_hue, u(0.35, 0.7), u(0.25, 0.6)),
            M_PILASTER: pick(0.5, light, wall * 0.8),
            M_STRING: light * 0.95,
            M_BALCONY: pick(0.4, 0.15, light),
            M_EDGE: wall * 0.55,
            M_GF_WALL: gf_wall,
            M_GF_MORTAR: gf_wall * 0.62,
            M_PLINTH: gf_wall * 0.6,
            M_SHOP_GLASS: _hsv(u(), u(0.1, 0.5), u(0.2, 0.5)),
            M_FRAME: pick(0.5, dark, 0.12),
            M_DOOR: dark,
            M_SIGN: vivid[0],
            M_INK: pick(0.5, 0.97, 0.08),
            M_AWN_A: vivid[1],
            M_AWN_B: pick(0.5, 0.93, vivid[2]),
            M_LIT: np.stack([np.ones(nb + 1), u(0.78, 0.9), u(0.42, 0.62)], 1),
        }
        pal = np.zeros((nb + 1, _NMAT, 3))
        for mat, rgb in colours.items():
            pal[:, mat] = rgb
        if repetitive:  # each block's walls painted their own tint: a large-scale cue, the shapes stay the same
            tint = 1 + REPEAT_BLOCK_TINT * np.random.default_rng([*self._key, 23]).uniform(
                -1, 1, (len(self._blk_ij), 3)
            )
            walls = [M_WALL, M_WALL_ALT, M_CORNICE, M_EDGE, M_GF_WALL, M_GF_MORTAR, M_PLINTH, M_PILASTER, M_SURROUND]
            pal[:-1, walls] = np.minimum(pal[:-1, walls] * np.repeat(tint, 4 * _KSEG, axis=0)[:, None], 1)
        self._pal = pal.astype(np.float32)
        self._build_profiles()

    def _build_profiles(self):
        """Per building, the zone code and glass floor index at every 1/Z_RES m of height."""
        used = np.flatnonzero(self._b["width"][:-1] > 0)  # the last row stays sky: columns that hit nothing
        b = {k: v[used, None].astype(np.float32) for k, v in self._b.items()}
        z = ((np.arange(_QN, dtype=np.float32) - 0.5) / Z_RES)[None, :]
        gf, top, sill, wh = b["gf"], b["gf"] + b["floors"] * b["fh"], b["sill"], b["wh"]
        zf = (z - gf) / b["fh"]
        fl = np.floor(zf)
        fv = zf - fl
        up = (z >= gf) & (z < top)
        sur = np.maximum(b["sur"] / b["fh"], 0.03)
        glass = up & (fv >= sill) & (fv < sill + wh)
        bar = sill + 0.62 * wh
        zone = np.where(z < b["height"], Z_CORNICE, Z_SKY).astype(np.uint8)
        rules = [
            (up, Z_WALL),
            (up & ((fv >= sill - sur) & (fv < sill + wh + sur)), Z_SILL),
            (glass, Z_GLASS),
            (glass & (fv >= sill + 0.85 * wh), Z_GLASS_TOP),
            (glass & (b["mullion"] > 0) & (fv >= bar) & (fv < bar + 0.06 / b["fh"]), Z_GLASS_BAR),
            (up & (b["string"] > 0) & (fv < 0.05), Z_STRING),
            (
                up
                & (b["balcony"] > 0)
                & (fl - np.floor(fl / b["bal_every"]) * b["bal_every"] == 0)
                & (fv < 1.05 / b["fh"]),
                Z_BALC,
            ),
            (z < gf, Z_GF),
            ((z < gf - 1.1) & (z >= 0.35), Z_SHOP),
            ((z < gf - 1.1) & (z >= gf - 1.22), Z_SHOP_BAR),
            (z < 0.35, Z_PLINTH),
            ((b["awning"] > 0) & (z >= gf - 1.75) & (z < gf - 1.1), Z_AWNING),
            ((b["sign"] > 0) & (z >= gf - 0.95) & (z < gf - 0.3), Z_SIGN),
        ]
        for k, zone_id in enumerate((Z_TXT_B, Z_TXT_M, Z_TXT_T)):
            rules.append(((b["sign"] > 0) & (z >= gf - 0.85 + 0.15 * k) & (z < gf - 0.7 + 0.15 * k), zone_id))
        for mask, value in rules:
            np.copyto(zone, value, where=mask)
        zp, zr = z / b["pattern_p"], z / np.float32(0.5)
        zp -= np.floor(zp)
        duty = np.choose(b["pattern"].astype(int), [0.0, 0.15, 0.5, 0.0, 0.5, 0.12]).astype(np.float32)
        bit = (up & (zp < duty)) | ((z < gf - 0.3) & (b["rustic"] > 0) & (zr - np.floor(zr) < 0.12))
        zone[:, 0] = Z_GROUND
        prof = np.full((len(self._pal), _QN), Z_SKY, np.uint8)
        prof[:, 0] = Z_GROUND
        prof[used] = zone + _NZ * (bit & (zone != Z_SKY) & (zone != Z_GROUND))
        floors = np.full(prof.shape, -1, np.int16)
        floors[used] = np.where((zone == Z_GLASS) | (zone == Z_GLASS_TOP), fl, -1)
        self._prof, self._floor_prof = prof.ravel(), floors.ravel()

    def _build_lamps(self):
        x0, y0, x1, y1 = self._x0, self._y0, self._x0 + BLOCK_M, self._y0 + BLOCK_M
        out = STREET_M / 2 - LAMP_LAT_M
        pos = [(x0 + u, y0 - out) for u in LAMP_U_M] + [(x0 + u, y1 + out) for u in LAMP_U_M]
        pos += [(x0 - out, y0 + u) for u in LAMP_U_M] + [(x1 + out, y0 + u) for u in LAMP_U_M]
        self._lamps = np.concatenate([np.stack(p, 1) for p in pos])

    def _street_offsets(self, east, north):
        """Distance across the nearest street and along it from the nearest intersection centre."""
        ax = np.abs(east - PITCH_M * np.round(east / PITCH_M))
        ay = np.abs(north - PITCH_M * np.round(north / PITCH_M))
        return np.minimum(ax, ay), np.maximum(ax, ay)

    def inside_building(self, east, north) -> np.ndarray:
        """Whether points lie inside a built block (streets and piazzas are outside)."""
        east, north = np.asarray(east, float), np.asarray(north, float)
        i, j = (np.floor(v / PITCH_M).astype(int) + GRID_BLOCKS // 2 for v in (east, north))
        in_grid = (i >= 0) & (i < GRID_BLOCKS) & (j >= 0) & (j < GRID_BLOCKS)
        built = in_grid & ~self._piazza[np.clip(i * GRID_BLOCKS + j, 0, len(self._piazza) - 1)]
        return (self._street_offsets(east, north)[0] > STREET_M / 2) & built

    # ---------------------------------------------------------------- ray casting
    def _cast(self, cx: float, cy: float, sx: np.ndarray, sy: np.ndarray):
        """Nearest block face along unit horizontal rays: distance (inf: none), building id, face."""
        near = (
            np.hypot(
                np.maximum.reduce([self._x0 - cx, cx - self._x0 - BLOCK_M, 0 * self._x0]),
                np.maximum.reduce([self._y0 - cy, cy - self._y0 - BLOCK_M, 0 * self._y0]),
            )
            < MAX_RANGE_M
        )
        blocks = np.flatnonzero(near & ~self._piazza)
        if not len(blocks):
            none = np.zeros(len(sx), int)
            return np.full(len(sx), np.inf), none + len(self._pal) - 1, none, np.zeros(len(sx))
        # float32 is ample for metres within MAX_RANGE_M and halves the cost of the (blocks, columns) slabs.
        x0, y0 = (self._x0[blocks, None] - cx).astype(np.float32), (self._y0[blocks, None] - cy).astype(np.float32)
        isx = (1.0 / np.where(np.abs(sx) < 1e-12, 1e-12, sx)).astype(np.float32)
        isy = (1.0 / np.where(np.abs(sy) < 1e-12, 1e-12, sy)).astype(np.float32)
        tx0, tx1 = x0 * isx, (x0 + np.float32(BLOCK_M)) * isx
        ty0, ty1 = y0 * isy, (y0 + np.float32(BLOCK_M)) * isy
        tminx, tminy = np.minimum(tx0, tx1), np.minimum(ty0, ty1)
        tnear = np.maximum(tminx, tminy)
        tfar = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
        tnear = np.where((tnear <= tfar) & (tnear > 1e-6) & (tnear < MAX_RANGE_M), tnear, np.inf)
        k = np.argmin(tnear, axis=0)
        cols = np.arange(len(sx))
        d = tnear[k, cols].astype(np.float64)
        xside = tminx[k, cols] >= tminy[k, cols]
        face = np.where(xside, np.where(sx > 0, 3, 1), np.where(sy > 0, 0, 2))
        blk = blocks[k]
        hit = np.isfinite(d)
        dd = np.where(hit, d, 0.0)
        u = np.clip(np.where(xside, cy + dd * sy - self._y0[blk], cx + dd * sx - self._x0[blk]), 0, BLOCK_M - 1e-9)
        seg = (u[:, None] >= self._cuts[blk, face, 1:_KSEG]).sum(1)
        bid = np.where(hit, (blk * 4 + face) * _KSEG + seg, len(self._pal) - 1)
        return d, bid, face, u

    def facade_hits(self, east: float, north: float, headings_deg) -> dict:
        """What horizontal rays from a point hit: distance (inf: nothing within range), building id, face."""
        a = np.radians(np.asarray(headings_deg, float))
        d, bid, face, u = self._cast(float(east), float(north), np.sin(a), np.cos(a))
        return {"distance": d, "building": bid, "face": face, "u": u}

    def _cast_lamps(self, cx, cy, sx, sy, d):
        """Nearest lamp post in front of the facade per column: distance (inf: none), whether the shaft is hit."""
        rel = self._lamps - (cx, cy)
        rel = rel[np.hypot(*rel.T) < 80.0]
        tc = rel[:, :1] * sx + rel[:, 1:] * sy
        b2 = (rel**2).sum(1)[:, None] - tc**2
        tc = np.where((b2 < 0.2**2) & (tc > 0.3), tc, np.inf)
        if not len(rel):
            return np.full(len(sx), np.inf), np.zeros(len(sx), bool)
        k = np.argmin(tc, axis=0)
        cols = np.arange(len(sx))
        tp = tc[k, cols]
        return np.where(tp < d, tp, np.inf), b2[k, cols] < 0.08**2

    # ---------------------------------------------------------------- shading
    def _column_materials(self, bid, u):
        """(columns, codes) material ids: where each column crosses the window grid, shop fronts, lettering."""
        b = self._b
        ul, wb, ws = u - b["start"][bid], b["width"][bid], b["ws"][bid]
        nwin = np.maximum(np.floor((wb - 1.0) / ws), 1)
        t = (ul - (wb - nwin * ws) / 2) / ws
        ix = np.floor(t)
        c = np.abs(t - ix - 0.5) * ws  # metres from the nearest window's centre line
        inside, hw, sur = (t >= 0) & (t < nwin), b["ww"][bid] / 2, b["sur"][bid]
        ucls = np.full(len(bid), U_WALL)
        ucls[inside & b["pilasters"][bid] & (c > ws / 2 - 0.2)] = U_PIL
        ucls[inside & b["shutters"][bid] & (c < np.minimum(2 * hw + sur, ws / 2 - 0.1))] = U_SHUT
        ucls[inside & (c < hw + sur)] = U_SURR
        ucls[inside & (c < hw)] = U_WIN
        ucls[inside & b["mullion"][bid] & (c < 0.035)] = U_MULL
        ucls[(ul < 0.18) | (ul > wb - 0.18)] = U_EDGE
        su = wb / np.maximum(np.round(wb / b["shop_w"][bid]), 1)
        fs = np.abs(ul / su - np.floor(ul / su) - 0.5)  # from the middle of this shop unit, in units
        gcls = np.where(fs < 0.34, np.where(np.floor(ul / 0.45) % 2 == 0, G_GLASS_A, G_GLASS_B), G_PIER)
        gcls[(fs >= 0.34) & (fs < 0.38)] = G_FRAME
        gcls[np.abs(ul / su - np.floor(ul / su) - b["door_at"][bid]) * su < 0.55] = G_DOOR
        # Sign lettering: 0.1 m stroke columns, three per letter then a gap, over the middle of each shop unit.
        slot = np.floor(ul / 0.1).astype(np.int64)
        glyph = (self._look[bid] * 7919 + slot * 104729) % 9973 % (len(_GLYPHS) - 1) + 1
        glyph[(slot % 4 == 0) & (glyph > 3)] = 1  # most letters start with a full stroke
        glyph[(slot % 4 == 3) | (fs > 0.3)] = 0
        mats = _MAT[ucls, gcls, glyph]
        # Wall pattern: the profile's bit says where in height, this column's bit where along the facade.
        kind = b["pattern"][bid]
        tu = ul / b["pattern_p"][bid]
        tu -= np.floor(tu)
        pu = np.where(kind == P_GRID, tu < 0.12, tu < 0.5) & np.isin(kind, (P_VSTRIPES, P_CHECKER, P_GRID))
        alt1 = np.isin(kind, (P_GROOVE, P_BANDS, P_GRID)) | ((kind == P_CHECKER) & ~pu)
        bit = ((np.arange(_NCODE) // _NZ) % 2 == 1)[None, :]
        mats = np.where((mats == M_WALL) & np.where(bit, alt1[:, None], pu[:, None]), M_WALL_ALT, mats)
        return mats, ix

    def _colour_table(self, night, bid, face, u, d, tp, tan_rows, mats, cam_h):
        """One uint8 colour table for the whole image: per column x code, per row sky, per row x ground
        material x lamp light, per column lamp post; fog and lighting are baked in, so a pixel is one lookup."""
        b = self._b
        fog_rgb, zen_rgb, fog_m = (
            (np.array([0.10, 0.11, 0.17]), np.array([0.02, 0.03, 0.08]), 140.0)
            if night
            else (np.array([0.78, 0.85, 0.93]), np.array([0.32, 0.52, 0.85]), 250.0)
        )
        fog = lambda dist: (1 - np.exp(-np.where(np.isfinite(dist), dist, 1e9) / fog_m))  # noqa: E731
        rgb = self._pal[bid]
        if night:
            lamp_u = np.exp(-((u - np.floor(u / 20.0) * 20.0 - 10.0) ** 2) / 18.0).astype(np.float32)
            rgb = rgb * (0.08 + 0.3 * lamp_u)[:, None, None]
            lit = self._pal[-1, M_LIT]
            rgb[:, M_LIT] = lit
            rgb[:, M_SHOP_GLASS] = np.where(b["shop_lit"][bid, None], lit * 0.75, rgb[:, M_SHOP_GLASS])
            for m in (M_SIGN, M_INK):
                rgb[:, m] = np.where(b["sign_lit"][bid, None], self._pal[bid, m], rgb[:, m])
        else:
            rgb = rgb * self._face_shade[face][:, None, None]
        f = fog(d)[:, None, None]
        col_rgb = _to_u8(rgb * (1 - f) + fog_rgb * f).reshape(-1, 3)
        col_tab = np.take(col_rgb, (np.arange(len(bid))[:, None] * _NMAT + mats).ravel(), axis=0)
        f = np.exp(-np.maximum(np.arctan(tan_rows), 0) / 0.35)[:, None]
        sky_tab = zen_rgb * (1 - f) + fog_rgb * f
        nlev = _NIGHT_LEVELS if night else 1
        ground = (
            _GROUND_RGB[:, None, :] * (0.07 if night else 1.0)
            + (np.arange(nlev) / (_NIGHT_LEVELS - 1))[None, :, None]
            * np.array([1.0, 0.75, 0.45])
            * 0.55
            * _GROUND_RGB[:, None, :]
        )
        f = fog(cam_h / np.maximum(-tan_rows, 1e-9))[:, None, None, None]
        ground_tab = ground[None] * (1 - f) + fog_rgb * f
        pole = (
            np.array([[0.03, 0.03, 0.035], [1.0, 0.92, 0.7]])
            if night
            else np.array([[0.2, 0.23, 0.22], [0.33, 0.33, 0.31]])
        )
        f = fog(tp)[:, None, None]
        pole_tab = pole[None] * (1 - f) + fog_rgb * f
        tables = [col_tab, _to_u8(sky_tab), _to_u8(ground_tab.reshape(-1, 3)), _to_u8(pole_tab.reshape(-1, 3))]
        return np.concatenate(tables), [int(o) for o in np.cumsum([0] + [len(x) for x in tables])]

    @staticmethod
    def _ground_material(lat, along, night):
        """Road, kerb, sidewalk, lane dashes, zebra crossings (and lamp pools at night), from street offsets
        given in units of the street pitch; returns material * levels + light level."""
        nlev = _NIGHT_LEVELS if night else 1
        per_m = np.float32(1 / PITCH_M)
        road = np.float32(ROAD_HALF_M) * per_m
        gm = (lat >= road).view(np.uint8) * np.uint8(nlev * G_SIDEWALK)
        gm[(lat >= road - np.float32(0.2) * per_m) & (lat < road)] = nlev * G_KERB
        dash = (lat < np.float32(0.08) * per_m) & (along > np.float32(STREET_M / 2 + 3) * per_m)
        zebra = (
            (along > np.float32(STREET_M / 2 + 0.5) * per_m)
            & (along < np.float32(STREET_M / 2 + 3.5) * per_m)
            & (lat < road - np.float32(0.3) * per_m)
        )
        for cand, coord, period in ((dash, along, 6.0), (zebra, lat, 0.9)):  # 3 m dashes; 45 cm zebra stripes
            sel = np.flatnonzero(cand)
            v = coord.ravel()[sel] * np.float32(PITCH_M / period)
            gm.ravel()[sel[v - np.floor(v) < 0.5]] = nlev * G_MARK
        if night:
            pool = np.exp(
                (
                    (lat - np.float32(LAMP_LAT_M) * per_m) ** 2
                    + (along - np.float32(STREET_M / 2 + LAMP_U_M[0]) * per_m) ** 2
                )
                * np.float32(-(PITCH_M**2) / 18.0)
            )
            gm += np.minimum(pool * nlev, nlev - 1).astype(np.uint8)
        return gm

    def _render(self, cx, cy, hx, hy, tan_rows, night, cam_h=CAMERA_HEIGHT_M, seed_extra=()):
        """Columns are horizontal rays (hx, hy) of length L; the ray of row r rises tan_rows[r] per L run."""
        hx, hy = np.asarray(hx, float), np.asarray(hy, float)
        L = np.hypot(hx, hy)
        d, bid, face, u = self._cast(cx, cy, hx / L, hy / L)
        tp, shaft = self._cast_lamps(cx, cy, hx / L, hy / L, np.where(np.isfinite(d), d, MAX_RANGE_M))
        mats, ix = self._column_materials(bid, u)
        table, offsets = self._colour_table(night, bid, face, u, d, tp, tan_rows, mats, cam_h)
        ncol, nlev = len(hx), _NIGHT_LEVELS if night else 1
        dq = (np.where(np.isfinite(d), d, 1e6) / L * Z_RES).astype(np.float32)  # profile samples per unit tan
        q0 = np.float32(cam_h * Z_RES + 1)
        pbase = (bid * _QN).astype(np.int32)
        cbase = (np.arange(ncol) * _NCODE).astype(np.int32)
        look = self._look[bid].astype(np.uint64)  # lit windows: per building, or per module when repetitive
        colkey = ((look * 7919 + (ix + 1000).astype(np.uint64) * 104729) % 2**32).astype(np.uint32)
        lit_thr = (self._b["lit_frac"][bid] * 256).astype(np.uint32)
        pole_cols = np.flatnonzero(np.isfinite(tp))
        tpl = (tp[pole_cols] / L[pole_cols]).astype(np.float32)
        pole_idx = (offsets[3] + pole_cols * 2).astype(np.int32)
        gx, gy = (hx / PITCH_M).astype(np.float32), (hy / PITCH_M).astype(np.float32)
        c0x, c0y = np.float32(cx / PITCH_M), np.float32(cy / PITCH_M)
        out = np.empty((len(tan_rows), ncol, 3), np.uint8)
        for r0 in range(0, len(tan_rows), _ROWS_PER_CHUNK):
            tr = tan_rows[r0 : r0 + _ROWS_PER_CHUNK].astype(np.float32)[:, None]
            rows = np.arange(r0, r0 + len(tr), dtype=np.int32)[:, None]
            q = tr * dq
            q += q0
            np.clip(q, 0, _QN - 1, out=q)
            qi = q.astype(np.int32)
            qi += pbase
            code = self._prof[qi]
            if night:  # a deterministic hash per (building, window column, floor) decides which windows are lit
                flo = self._floor_prof[qi]
                h = colkey + flo.astype(np.uint32) * np.uint32(2654435761)
                h ^= h >> 15
                h *= np.uint32(2246822519)
                code += ((flo >= 0) & ((h >> 24) < lit_thr)).view(np.uint8) * np.uint8(2 * _NZ)
            idx = code + cbase
            if tr[0, 0] > 0:
                np.copyto(idx, offsets[1] + rows, where=code == Z_SKY)
            if tr[-1, 0] < 0:
                rr = np.float32(cam_h) / np.maximum(-tr, np.float32(1e-6))
                tx, ty = rr * gx + c0x, rr * gy + c0y  # ground point, in street pitches
                tx -= np.rint(tx)
                ty -= np.rint(ty)
                np.abs(tx, out=tx)
                np.abs(ty, out=ty)
                gm = self._ground_material(np.minimum(tx, ty), np.maximum(tx, ty), night)
                np.copyto(idx, offsets[2] + rows * (4 * nlev) + gm, where=code == Z_GROUND)
            if len(pole_cols):
                zp = tr * tpl + np.float32(cam_h)
                sub = idx[:, pole_cols]
                np.copyto(sub, pole_idx, where=(zp >= 0) & (zp < POLE_H_M - 0.5) & shaft[pole_cols])
                np.copyto(sub, pole_idx + 1, where=(zp >= POLE_H_M - 0.5) & (zp < POLE_H_M))
                idx[:, pole_cols] = sub
            np.take(table, idx, axis=0, out=out[r0 : r0 + len(tr)])
        if night:
            # Sensor noise: two uniform 3-bit draws per channel, added and subtracted with saturation.
            noise = np.random.default_rng([*self._key, *seed_extra]).integers(0, 256, out.shape, dtype=np.uint8)
            out = cv2.subtract(cv2.add(out, noise & 7), noise >> 5)
        return out

    def render_panorama(
        self,
        east: float,
        north: float,
        heading_deg: float = 0.0,
        night: bool = False,
        height: int = 1792,
        width: int = 3584,
        band_rows: int | None = None,
    ) -> np.ndarray:
        """Equirectangular H x W x 3 uint8. With band_rows, only that many central rows are ray cast and
        the rest is a flat fill (sky colour above, ground colour below), for callers that only crop the band."""
        if band_rows is None:
            return self.render_band(east, north, heading_deg, night, height, width, band_rows=height)
        band = self.render_band(east, north, heading_deg, night, height, width, band_rows)
        r0 = (height - band.shape[0]) // 2
        out = np.empty((height, width, 3), np.uint8)
        out[r0 : r0 + len(band)] = band
        out[:r0] = band[0].mean(axis=0).astype(np.uint8)
        out[r0 + len(band) :] = band[-1].mean(axis=0).astype(np.uint8)
        return out

    def render_band(
        self,
        east: float,
        north: float,
        heading_deg: float = 0.0,
        night: bool = False,
        height: int = 1792,
        width: int = 3584,
        band_rows: int = 512,
    ) -> np.ndarray:
        """Only the band_rows central rows of the H x W panorama (|elevation| <= band_rows / H * 90 degrees)."""
        if not (0 < band_rows <= height and width > 0):
            raise InputError(f"band of {band_rows} rows does not fit a {height}-row panorama", field="band_rows")
        r0 = (height - band_rows) // 2
        az = np.radians(heading_deg + (np.arange(width) + 0.5) / width * 360.0 - 180.0)
        elev = np.radians(90.0 - (np.arange(r0, r0 + band_rows) + 0.5) / height * 180.0)
        key = (int(round(east * 100)) % 2**31, int(round(north * 100)) % 2**31, int(heading_deg * 100) % 36000)
        return self._render(float(east), float(north), np.sin(az), np.cos(az), np.tan(elev), night, seed_extra=key)

    def render_perspective(
        self,
        east: float,
        north: float,
        heading_deg: float,
        fov_deg: float,
        width: int = 640,
        height: int = 480,
        night: bool = False,
        camera_height_m: float = CAMERA_HEIGHT_M,
    ) -> np.ndarray:
        """Pinhole photo, pitch 0, square pixels, horizontal field of view fov_deg."""
        if not 0 < fov_deg < 180:
            raise InputError(f"{fov_deg} is not in (0, 180)", field="fov_deg")
        h, tf = math.radians(heading_deg), math.tan(math.radians(fov_deg) / 2)
        a = ((np.arange(width) + 0.5) / width * 2 - 1) * tf
        bv = (1 - (np.arange(height) + 0.5) / height * 2) * tf * height / width
        key = (int(round(east * 100)) % 2**31, int(round(north * 100)) % 2**31, int(heading_deg * 100) % 36000, 1)
        return self._render(
            float(east),
            float(north),
            math.sin(h) + a * math.cos(h),
            math.cos(h) - a * math.sin(h),
            bv,
            night,
            cam_h=camera_height_m,
            seed_extra=key,
        )

    # ---------------------------------------------------------------- places
    def pano_positions(self, n: int) -> np.ndarray:
        """(n, 2) east/north points on street centre lines, PANO_SPACING_M apart, nearest the centre first."""
        k = np.arange(-GRID_BLOCKS // 2 + 1, GRID_BLOCKS // 2)
        lines, steps = np.meshgrid(k * PITCH_M, np.arange(len(k) * 4 - 3) * PANO_SPACING_M + k[0] * PITCH_M)
        lines, steps = lines.ravel(), steps.ravel()
        ns = np.stack([lines, steps], 1)[steps % PITCH_M != 0]  # intersections belong to east-west streets
        pts = np.concatenate([ns, np.stack([steps, lines], 1)])
        if n > len(pts):
            raise InputError(f"at most {len(pts)} panoramas fit in a synthetic city", field="n_panoramas")
        order = np.lexsort((pts[:, 1], pts[:, 0], np.round(np.hypot(*pts.T), 6)))
        return pts[order[:n]]

    def pois(self) -> list[dict]:
        """Metro stops at some intersections and a few landmarks mid-block, with plausible Italian names."""
        rng = np.random.default_rng([*self._key, 3])
        names = [
            "Garibaldi",
            "Cavour",
            "Mazzini",
            "Verdi",
            "Dante",
            "Marconi",
            "San Carlo",
            "Solferino",
            "Castello",
            "Vittorio Veneto",
            "Repubblica",
            "Duomo",
            "Porta Nuova",
            "San Marco",
            "Carducci",
            "Machiavelli",
            "Colombo",
            "Galilei",
            "Leopardi",
            "Bellini",
            "Rossini",
            "Manzoni",
            "Volta",
            "Fermi",
        ]
        names = [names[i] for i in rng.permutation(len(names))]
        span = np.arange(-4, 5)
        ij = np.stack(np.meshgrid(span, span), -1).reshape(-1, 2)
        stops = ij[rng.choice(len(ij), 7, replace=False)] * PITCH_M
        out = [("Metro " + names[i], *stops[i], "metro") for i in range(7)]
        kinds = [
            ("Piazza", "square"),
            ("Museo", "museum"),
            ("Chiesa di", "church"),
            ("Mercato", "market"),
            ("Teatro", "theatre"),
        ]
        spots = ij[rng.choice(len(ij), len(kinds), replace=False)]
        for n, ((prefix, kind), (i, j)) in enumerate(zip(kinds, spots)):
            out.append((f"{prefix} {names[7 + n]}", i * PITCH_M + PITCH_M / 2, j * PITCH_M, kind))
        result = []
        for name, east, north, kind in out:
            lat, lng = offset_to_lat_lng(self.lat, self.lng, east, north)
            result.append({"name": name, "lat": round(float(lat), 7), "lng": round(float(lng), 7), "kind": kind})
        return result

    def sample_queries(self, panos: np.ndarray, n: int, defaults: QueryDefaults = QueryDefaults()) -> list[dict]:
        """Street points min..max offset from the nearest panorama, with random heading, fov and night."""
        if n and not len(panos):
            raise InputError("queries need at least one panorama", field="n_panoramas")
        rng = np.random.default_rng([*self._key, 5])
        lo, hi = defaults.min_offset_m + 0.05, defaults.max_offset_m - 0.05  # margin for lat/lng rounding
        out, tries = [], 0
        while len(out) < n:
            tries += 1
            if tries > 1000 * (n + 1):
                raise InputError("could not place queries; widen the offset range", field="query_defaults")
            angle, radius = rng.uniform(0, 2 * math.pi), rng.uniform(lo, hi)
            p = panos[rng.integers(len(panos))] + radius * np.array([math.sin(angle), math.cos(angle)])
            lat_m, _ = self._street_offsets(p[0], p[1])
            nearest = np.hypot(*(panos - p).T).min()
            if lat_m <= defaults.max_lateral_m and lo <= nearest <= hi:
                out.append(
                    {
                        "east": float(p[0]),
                        "north": float(p[1]),
                        "heading": round(float(rng.uniform(0, 360)), 2),
                        "fov_deg": round(float(rng.uniform(defaults.min_fov_deg, defaults.max_fov_deg)), 1),
                    }
                )
        night = rng.permutation(n) < round(n * defaults.night_fraction)
        for q, is_night in zip(out, night):
            q["night"] = bool(is_night)
        return out


def write_queries(
    city: SyntheticCity,
    out_dir,
    panos: np.ndarray,
    n_queries: int,
    query_defaults: QueryDefaults = QueryDefaults(),
    stem: str = "queries",
    progress: Callable[[int, int], None] | None = None,
) -> str:
    """Ground-truth query photos near the panoramas at `panos` (east/north) into out_dir/<stem>/ and <stem>.csv
    (so one gallery can get several query sets); returns the CSV's path."""
    out = Path(out_dir)
    (out / stem).mkdir(parents=True, exist_ok=True)
    # The panoramas' positions as written (rounded to 7 decimals), so offset_m agrees with the CSVs.
    pano_ll = np.array(
        [[round(float(v), 7) for v in offset_to_lat_lng(city.lat, city.lng, east, north)] for east, north in panos]
    ).reshape(-1, 2)
    with open(out / f"{stem}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["path", "lat", "lng", "city", "heading", "fov_deg", "night", "offset_m"])
        for k, q in enumerate(city.sample_queries(panos, n_queries, query_defaults)):
            lat, lng = (round(float(v), 7) for v in offset_to_lat_lng(city.lat, city.lng, q["east"], q["north"]))
            offset = float(haversine_m(lat, lng, pano_ll[:, 0], pano_ll[:, 1]).min())
            image = city.render_perspective(
                q["east"],
                q["north"],
                q["heading"],
                q["fov_deg"],
                query_defaults.width,
                query_defaults.height,
                night=q["night"],
            )
            path = f"{stem}/{city.name}_q{k:04d}.jpg"
            Image.fromarray(image).save(out / path, quality=90)
            w.writerow(
                [
                    path,
                    f"{lat:.7f}",
                    f"{lng:.7f}",
                    city.name,
                    q["heading"],
                    q["fov_deg"],
                    int(q["night"]),
                    f"{offset:.2f}",
                ]
            )
            if progress:
                progress(k + 1, n_queries)
    return str(out / f"{stem}.csv")


def write_city(
    name: str,
    out_dir,
    n_panoramas: int = 100,
    n_queries: int = 60,
    seed: int = 0,
    query_defaults: QueryDefaults = QueryDefaults(),
    progress: Callable[[int, int], None] | None = None,
    pano_height: int = 1792,
    center: tuple[float, float] | None = None,
    style: str = "default",
) -> dict:
    """Generate a city's panoramas, POIs and ground-truth queries under out_dir; returns the paths written."""
    if center is None and name not in DEMO_CITIES:
        raise NotFoundError(
            f"unknown demo city {name!r}; known: {', '.join(DEMO_CITIES)} (or pass center)", field="city"
        )
    city = SyntheticCity(name, *(center or DEMO_CITIES[name]), seed=seed, style=style)
    out = Path(out_dir)
    (out / "panoramas").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([*city._key, 11])
    panos = city.pano_positions(n_panoramas)
    total, done = n_panoramas + n_queries, 0
    with open(out / "panoramas.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["pano_id", "path", "lat", "lng", "date", "city", "heading"])
        for k, (east, north) in enumerate(panos):
            heading = round(float(rng.uniform(0, 360)), 2)
            date = f"{rng.integers(2008, 2025)}-{rng.integers(1, 13):02d}"
            lat, lng = (round(float(v), 7) for v in offset_to_lat_lng(city.lat, city.lng, east, north))
            pano_id = f"{name}_p{k:05d}"
            image = city.render_panorama(east, north, heading, height=pano_height, width=2 * pano_height)
            Image.fromarray(image).save(out / "panoramas" / f"{pano_id}.jpg", quality=90)
            w.writerow([pano_id, f"panoramas/{pano_id}.jpg", f"{lat:.7f}", f"{lng:.7f}", date, name, heading])
            done += 1
            if progress:
                progress(done, total)
    with open(out / "pois.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["name", "lat", "lng", "kind"])
        for poi in city.pois():
            w.writerow([poi["name"], f"{poi['lat']:.7f}", f"{poi['lng']:.7f}", poi["kind"]])
    write_queries(
        city,
        out,
        panos,
        n_queries,
        query_defaults,
        progress=(lambda d, _: progress(n_panoramas + d, total)) if progress else None,
    )
    return {
        "root": str(out),
        "panoramas_csv": str(out / "panoramas.csv"),
        "queries_csv": str(out / "queries.csv"),
        "pois_csv": str(out / "pois.csv"),
        "panoramas_dir": str(out / "panoramas"),
        "queries_dir": str(out / "queries"),
    }
