"""The one geo-distance function, the small coordinate helpers built on it, and the convex hull of points."""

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


def convex_hull(lat, lng) -> dict | None:
    """The convex hull of points as a GeoJSON geometry ([lng, lat] order, as RFC 7946 has it): a Polygon whose
    closed ring runs counterclockwise through hull vertices that are input points; a LineString between the two
    ends when the points lie on one line (two distinct points included); a Point for one; None for none.

    The hull is taken in the lng/lat plane, which is the web map's (Mercator) plane but for the bow of long edges:
    under 2 m for an edge 10 km long at 45°, so a city's outline holds its points. Every vertex is an input
    point. Exact over all the points (qhull: about 0.2 s per million).
    """
    # scipy comes with py360convert (a dependency); it is slow to import and only the hull needs it here
    from scipy.spatial import ConvexHull, QhullError  # noqa: PLC0415

    points = np.column_stack([np.asarray(lng, np.float64), np.asarray(lat, np.float64)])
    points = points[np.isfinite(points).all(axis=1)]
    if not len(points):
        return None
    try:
        ring = points[ConvexHull(points).vertices]  # 2-D: counterclockwise
    except QhullError:  # under 3 distinct points, or all on one line
        distinct = np.unique(points, axis=0)  # sorted by lng then lat: along a line the ends come first and last
        if len(distinct) == 1:
            return {"type": "Point", "coordinates": distinct[0].tolist()}
        return {"type": "LineString", "coordinates": [distinct[0].tolist(), distinct[-1].tolist()]}
    return {"type": "Polygon", "coordinates": [[*ring.tolist(), ring[0].tolist()]]}
