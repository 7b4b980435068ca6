"""The one geo-distance function and the small coordinate helpers built on it."""

from __future__ import annotations

import math

import numpy as np

from vpr.errors import InputError

EARTH_RADIUS_M = 6_371_008.8
METRES_PER_DEGREE_LAT = math.pi * EARTH_RADIUS_M / 180.0  # consistent with haversine_m


def haversine_m(lat1, lng1, lat2, lng2) -> np.ndarray:
    """Great-circle distance in metres; broadcasts over numpy arrays."""
    lat1, lng1, lat2, lng2 = (np.radians(np.asarray(v, dtype=np.float64)) for v in (lat1, lng1, lat2, lng2))
    a = np.sin((lat2 - lat1) / 2) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin((lng2 - lng1) / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def check_lat_lng(lat: float, lng: float, *, source: str | None = None, line: int | None = None) -> tuple[float, float]:
    """Parse and range-check a coordinate pair, naming the bad field."""
    out = []
    for name, value, limit in (("lat", lat, 90.0), ("lng", lng, 180.0)):
        try:
            number = float(value)
        except (TypeError, ValueError, OverflowError):  # OverflowError: a JSON integer past float's range
            raise InputError(f"{value!r} is not a number", source=source, line=line, field=name) from None
        if not np.isfinite(number) or abs(number) > limit:
            raise InputError(f"{number} is out of range [-{limit:g}, {limit:g}]", source=source, line=line, field=name)
        out.append(number)
    return out[0], out[1]


def offset_to_lat_lng(lat0: float, lng0: float, east_m, north_m):
    """Local east/north metres around (lat0, lng0) to lat/lng; exact enough within a city."""
    lat = lat0 + np.asarray(north_m) / METRES_PER_DEGREE_LAT
    lng = lng0 + np.asarray(east_m) / (METRES_PER_DEGREE_LAT * np.cos(np.radians(lat0)))
    return lat, lng


def lat_lng_to_offset(lat0: float, lng0: float, lat, lng):
    """Inverse of offset_to_lat_lng: lat/lng to local east/north metres."""
    north = (np.asarray(lat) - lat0) * METRES_PER_DEGREE_LAT
    east = (np.asarray(lng) - lng0) * METRES_PER_DEGREE_LAT * np.cos(np.radians(lat0))
    return east, north
