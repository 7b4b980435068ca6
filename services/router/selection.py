"""Which shards a query concerns: the exact great-circle distance from a circle's centre to a
shard's bounding box, built on vpr.geo.haversine_m (the one distance function).

Clamping lat and lng separately is not exact on a sphere: the nearest point of a meridian edge
lies poleward of the query's latitude. Over-estimating would skip a shard holding items inside
the circle, and the merged top-k would no longer equal a search over the union.
"""

from __future__ import annotations

import math

from vpr.geo import haversine_m

# Rounding in haversine_m must never exclude an item that lies exactly on the circle.
SELECTION_MARGIN_M = 0.01


def _clamp(value: float, low: float, high: float) -> float:
    return min(max(value, low), high)


def distance_to_bbox_m(lat: float, lng: float, bbox) -> float:
    """Metres from (lat, lng) to the nearest point of the box (0 inside). `bbox` has min_/max_ lat/lng.

    Boxes crossing the antimeridian are not supported (no city does).
    """
    min_lat, max_lat, min_lng, max_lng = bbox.min_lat, bbox.max_lat, bbox.min_lng, bbox.max_lng
    if min_lng <= lng <= max_lng:
        if min_lat <= lat <= max_lat:
            return 0.0
        # Along a meridian the nearest point keeps the longitude; the parallel edges are nearer than the corners.
        candidates = [(_clamp(lat, min_lat, max_lat), lng)]
    else:
        candidates = []
    phi = math.radians(lat)
    for edge_lng in (min_lng, max_lng):
        delta = math.radians((lng - edge_lng + 180.0) % 360.0 - 180.0)
        if abs(delta) < math.pi / 2:
            # Foot of the perpendicular from the point onto the edge's great circle (meridian),
            # clamped to the edge: distance along a meridian grows monotonically away from the foot.
            foot = math.degrees(math.atan2(math.tan(phi), math.cos(delta)))
            candidates.append((_clamp(foot, min_lat, max_lat), edge_lng))
        else:
            candidates += [(min_lat, edge_lng), (max_lat, edge_lng)]
    lats = [c[0] for c in candidates]
    lngs = [c[1] for c in candidates]
    return float(haversine_m(lat, lng, lats, lngs).min())


def touches(circle, bbox) -> bool:
    """Whether a GeoCircle reaches the box (so its shard may hold items inside the circle)."""
    return distance_to_bbox_m(circle.lat, circle.lng, bbox) <= circle.radius_m + SELECTION_MARGIN_M
