"""Geo-cells inside one city: which gallery items lie within a circle, without scanning them all.

A uniform grid in local metres (not h3): its square cells are enumerated exactly from the
circle's bounding box, and the exact haversine test then runs only on those cells' items.
"""

from __future__ import annotations

import math

import numpy as np

from vpr.geo import haversine_m, lat_lng_to_offset


class GeoCells:
    def __init__(self, lat: np.ndarray, lng: np.ndarray, cell_size_m: float = 250.0):
        self.lat = np.asarray(lat, np.float64)
        self.lng = np.asarray(lng, np.float64)
        self.cell_size_m = cell_size_m
        self.origin = (float(self.lat.mean()), float(self.lng.mean())) if len(self.lat) else (0.0, 0.0)
        cx, cy = self._cell_of(self.lat, self.lng)
        keys = self._key(cx, cy)
        self._order = np.argsort(keys, kind="stable")
        self._sorted_keys = keys[self._order]

    def _cell_of(self, lat, lng):
        east, north = lat_lng_to_offset(*self.origin, lat, lng)
        return np.floor(east / self.cell_size_m).astype(np.int64), np.floor(north / self.cell_size_m).astype(np.int64)

    @staticmethod
    def _key(cx, cy):
        # Cells of a city span far less than ±2^31 cells, so two int32 fit one int64 key.
        return (np.asarray(cx, np.int64) << 32) + (np.asarray(cy, np.int64) & 0xFFFFFFFF)

    def within(self, lat: float, lng: float, radius_m: float) -> np.ndarray:
        """Sorted positions of the items within `radius_m` metres of (lat, lng)."""
        if not len(self.lat):
            return np.zeros(0, np.int64)
        east, north = lat_lng_to_offset(*self.origin, lat, lng)
        # A small margin: the local projection is not exactly metric far from the origin.
        reach = radius_m * 1.01 + 1.0
        x0, x1 = math.floor((east - reach) / self.cell_size_m), math.floor((east + reach) / self.cell_size_m)
        y0, y1 = math.floor((north - reach) / self.cell_size_m), math.floor((north + reach) / self.cell_size_m)
        if (x1 - x0 + 1) * (y1 - y0 + 1) > len(self.lat):
            candidates = np.arange(len(self.lat))  # a circle bigger than the city: every item is a candidate
        else:
            xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
            keys = self._key(xs.ravel(), ys.ravel())
            starts = np.searchsorted(self._sorted_keys, keys, side="left")
            ends = np.searchsorted(self._sorted_keys, keys, side="right")
            candidates = np.concatenate([self._order[s:e] for s, e in zip(starts, ends)] or [np.zeros(0, np.int64)])
        inside = haversine_m(lat, lng, self.lat[candidates], self.lng[candidates]) <= radius_m
        return np.sort(candidates[inside]).astype(np.int64)
