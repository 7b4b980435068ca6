"""A training (or validation) set: gallery images and query images with positions, and for each query its
potential positives (gallery images within 10 m) and definite negatives (beyond 25 m), as NetVLAD's weak
supervision defines them: GPS says where, not which image shows the same view."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vpr.datasets import ImageRecord, read_images
from vpr.errors import InputError
from vpr.geo import haversine_m

POSITIVE_M = 10.0
NEGATIVE_M = 25.0


@dataclass
class TrainingSet:
    name: str  # where it came from, for the checkpoint's record
    gallery: list[ImageRecord]
    queries: list[ImageRecord]
    positives: list[np.ndarray] = field(init=False)  # per query: gallery indices within POSITIVE_M
    negatives: list[np.ndarray] = field(init=False)  # per query: gallery indices beyond NEGATIVE_M

    def __post_init__(self):
        if not self.gallery or not self.queries:
            raise InputError(f"training set {self.name!r} needs gallery images and queries", field="data")
        lat = np.array([r.lat for r in self.gallery])
        lng = np.array([r.lng for r in self.gallery])
        self.positives, self.negatives = [], []
        for query in self.queries:
            distance = haversine_m(query.lat, query.lng, lat, lng)
            self.positives.append(np.flatnonzero(distance <= POSITIVE_M))
            self.negatives.append(np.flatnonzero(distance > NEGATIVE_M))

    @classmethod
    def from_manifests(cls, gallery_csv: str | Path, queries_csv: str | Path) -> TrainingSet:
        """Two manifests of the library's formats (path,lat,lng,... or VPR file names)."""
        return cls(f"{gallery_csv} + {queries_csv}", read_images(gallery_csv), read_images(queries_csv))

    @classmethod
    def joined(cls, sets: list[TrainingSet]) -> TrainingSet:
        """One set of several (positives and negatives recomputed over the joined gallery)."""
        return cls(
            " + ".join(s.name for s in sets),
            [r for s in sets for r in s.gallery],
            [r for s in sets for r in s.queries],
        )

    @property
    def trainable(self) -> np.ndarray:
        """Indices of the queries with a potential positive and a negative (the others are skipped)."""
        return np.array([i for i, (p, n) in enumerate(zip(self.positives, self.negatives)) if len(p) and len(n)])
