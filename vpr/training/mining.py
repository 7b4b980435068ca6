"""Hard-negative mining as in NetVLAD: per query, draw a pool of random definite negatives, add the query's
previous hard negatives, and keep the hardest by a descriptor cache that the trainer refreshes every N
queries (written to disk as .npy, so a resumed run starts from the same cache)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


class NegativeMiner:
    def __init__(self, pool: int = 1000, hardest: int = 10, seed: int = 0):
        self.pool, self.hardest = pool, hardest
        self.rng = np.random.default_rng(seed)
        self.previous: dict[int, np.ndarray] = {}  # query index -> its last hard negatives
        self.gallery: np.ndarray | None = None  # the descriptor cache (gallery × D)
        self._warned = False

    def refresh(self, gallery_descriptors: np.ndarray, path: Path | None = None) -> None:
        """Replace the descriptor cache (and write it to `path` when given)."""
        self.gallery = np.asarray(gallery_descriptors, np.float32)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, self.gallery)

    def hard_negatives(self, query: int, query_descriptor: np.ndarray, negatives: np.ndarray) -> np.ndarray:
        """The `hardest` of query's definite negatives (gallery indices) nearest to it in the cache."""
        if self.gallery is None:
            raise RuntimeError("refresh the descriptor cache before mining")
        if len(negatives) < self.pool and not self._warned:
            log.warning(
                "only %d definite negatives for a pool of %d: the pool is all of them", len(negatives), self.pool
            )
            self._warned = True
        drawn = self.rng.choice(negatives, size=min(self.pool, len(negatives)), replace=False)
        candidates = np.union1d(drawn, self.previous.get(query, np.zeros(0, np.int64)))
        distances = ((self.gallery[candidates] - query_descriptor[None, :]) ** 2).sum(axis=1)
        chosen = candidates[np.argsort(distances, kind="stable")[: self.hardest]]
        self.previous[query] = chosen
        return chosen
