"""Search: query descriptors against one or more city galleries, predictions with everything a user sees.

This is the logic behind `vpr search`, the Python API, and (over the network) the shard and
router services: they call `predictions_for` and `merge_top_k` rather than re-implementing them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from vpr.errors import InputError, NotFoundError
from vpr.gallery.merge import merge_top_k
from vpr.gallery.store import GalleryStore, GalleryVersion
from vpr.geo import check_lat_lng

MAX_K = 100
# Confidence temperature in squared-L2 units: a gap of 0.1 between two candidates' distances
# makes the nearer one e (≈2.7) times as likely.
CONFIDENCE_TEMPERATURE = 0.1


@dataclass(frozen=True)
class SearchOptions:
    k: int = 10
    center: tuple[float, float] | None = None  # (lat, lng); the radius filter needs both
    radius_m: float | None = None
    cities: tuple[str, ...] = ()
    precision: int = 5

    def __post_init__(self):
        if not 1 <= self.k <= MAX_K:
            raise InputError(f"{self.k} is not allowed; k is 1 to {MAX_K}", field="k")
        if not 0 <= self.precision <= 5:
            raise InputError(f"{self.precision} is not allowed; precision is 0 (fastest) to 5 (most accurate)",
                             field="precision")
        if self.radius_m is not None and not (self.radius_m > 0 and math.isfinite(self.radius_m)):
            raise InputError(f"{self.radius_m} is not allowed; radius is metres > 0", field="radius_m")
        if self.center is not None:
            check_lat_lng(*self.center)

    @property
    def geo_filter(self) -> tuple[tuple[float, float], float] | None:
        if self.center is None or self.radius_m is None:
            return None
        return self.center, self.radius_m


@dataclass(frozen=True)
class Prediction:
    rank: int
    city: str
    item_key: str
    pano_id: str
    crop_index: int | None
    heading: float | None
    lat: float
    lng: float
    date: str
    distance: float  # squared L2 between descriptors (the thesis's knn_d)
    confidence: int  # 0–100, see confidences()
    metro: str  # nearest POI: "Porta Nuova a 1.25 Km"
    poi_name: str
    poi_distance_m: float | None
    image_path: str
    pano_path: str
    gallery_version: str

    def to_dict(self) -> dict:
        return asdict(self)


def confidences(distances: list[float]) -> list[int]:
    """0–100 per candidate: a softmax over the returned candidates' negative distances.

    100·exp(−dᵢ/T) / Σⱼ exp(−dⱼ/T), T = CONFIDENCE_TEMPERATURE. A clear winner gets most of the
    mass; near-ties share it. It compares candidates of one query, not queries with each other.
    """
    if not distances:
        return []
    values = -np.asarray(distances, np.float64) / CONFIDENCE_TEMPERATURE
    weights = np.exp(values - values.max())
    return [int(round(x)) for x in 100 * weights / weights.sum()]


def predictions_for(hits: list[tuple[float, GalleryVersion, int]]) -> list[Prediction]:
    """Turn merged (distance, gallery, position) hits into predictions with metadata and nearest POI."""
    scores = confidences([distance for distance, _, _ in hits])
    predictions = []
    for rank, ((distance, gallery, position), confidence) in enumerate(zip(hits, scores), start=1):
        item = gallery.items[position]
        poi = gallery.pois.nearest(item["lat"], item["lng"])
        predictions.append(Prediction(
            rank=rank, city=gallery.city, item_key=item["key"], pano_id=item["pano_id"],
            crop_index=item["crop_index"], heading=item["heading"], lat=item["lat"], lng=item["lng"],
            date=item["date"], distance=round(distance, 6), confidence=confidence,
            metro=poi.label if poi else "", poi_name=poi.name if poi else "",
            poi_distance_m=round(poi.distance_m, 1) if poi else None, image_path=item["path"],
            pano_path=item["pano_path"], gallery_version=gallery.version))
    return predictions


class LocalSearcher:
    """Searches every (or the named) city gallery of a store in this process."""

    def __init__(self, store: GalleryStore, embedder):
        self.store = store
        self.embedder = embedder
        self._galleries: dict[str, GalleryVersion] = {}

    def gallery(self, city: str) -> GalleryVersion:
        current = self.store.current_version(city)
        cached = self._galleries.get(city)
        if cached is None or cached.version != current:
            cached = self._galleries[city] = self.store.open(city)
        return cached

    def cities(self, wanted: tuple[str, ...] = ()) -> list[str]:
        available = self.store.cities()
        unknown = [c for c in wanted if c not in available]
        if unknown:
            raise NotFoundError(f"unknown city {unknown[0]!r}; cities: {', '.join(available) or 'none'}",
                                field="cities")
        if not available:
            raise NotFoundError(f"the gallery store {self.store.root} holds no city yet", field="cities")
        return list(wanted) or available

    def search_descriptors(self, descriptors: np.ndarray, options: SearchOptions) -> list[list[Prediction]]:
        per_city = []
        for city in self.cities(options.cities):
            gallery = self.gallery(city)
            geo = options.geo_filter
            found = gallery.search(descriptors, options.k, self.embedder.model_id,
                                   center=geo[0] if geo else None, radius_m=geo[1] if geo else None,
                                   precision=options.precision)
            per_city.append([[(d, gallery, p) for d, p in row] for row in found])
        return [predictions_for(merge_top_k([city[q] for city in per_city], options.k))
                for q in range(len(descriptors))]

    def search_images(self, images: list[np.ndarray], options: SearchOptions) -> list[list[Prediction]]:
        return self.search_descriptors(self.embedder.embed_pixels(images), options)
