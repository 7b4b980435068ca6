"""Re-ordering candidates by fused score, and re-ranking a gallery store's predictions."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpr.errors import InputError
from vpr.rerank.cache import LocalFeatureCache
from vpr.rerank.extractor import LocalFeatureExtractor
from vpr.rerank.features import LocalFeatures
from vpr.rerank.settings import MULTI_SCALE_SETTINGS, RerankSettings
from vpr.rerank.verification import verify


@dataclass
class RerankResult:
    order: np.ndarray  # candidate positions (into the input list), best first
    scores: np.ndarray  # fused score per input candidate
    inliers: np.ndarray  # verified inliers per input candidate
    matches: np.ndarray  # mutual nearest-neighbour matches per input candidate


def global_similarity(distances: np.ndarray) -> np.ndarray:
    """Squared L2 between unit descriptors -> cosine similarity."""
    return 1.0 - np.asarray(distances, np.float64) / 2.0


def fused_scores(inliers: np.ndarray, distances: np.ndarray, settings: RerankSettings) -> np.ndarray:
    """Fused scores of candidates in global order: inliers + fusion_weight × global cosine similarity,
    where every candidate but the global first is handicapped by (overtake_ratio − 1) × the first's
    inliers + overtake_margin. So a candidate overtakes the global first only when its verification is
    clearly stronger; where verification does not separate them (repetitive structure, where wrong
    places share matches), the global first stays first. The handicap is one constant per query, so
    the order of the other candidates among themselves is the plain fused order."""
    inliers = np.asarray(inliers, np.float64)
    scores = inliers + settings.fusion_weight * global_similarity(distances)
    if len(scores) > 1:
        scores[1:] -= (settings.overtake_ratio - 1.0) * inliers[0] + settings.overtake_margin
    return scores


def rerank(
    query_features: LocalFeatures,
    candidate_features: Sequence[LocalFeatures],
    global_distances: Sequence[float],
    settings: RerankSettings = MULTI_SCALE_SETTINGS,
) -> RerankResult:
    """Re-order candidates (in global order) by their fused scores (fused_scores). Ties keep the global
    order (stable sort)."""
    distances = np.asarray(global_distances, np.float64)
    if len(distances) != len(candidate_features):
        raise InputError(
            f"{len(candidate_features)} candidates but {len(distances)} distances", field="global_distances"
        )
    inliers, matches = verify(query_features, candidate_features, settings)
    scores = fused_scores(inliers, distances, settings)
    order = np.argsort(-scores, kind="stable")
    return RerankResult(order=order, scores=scores, inliers=inliers, matches=matches)


RERANK_CONFIDENCE_TEMPERATURE = 4.0  # in score units (≈ inliers): 4 more inliers make a candidate e× as likely


class GalleryReranker:
    """A store's gallery local features and the settings that verify them (vpr.search.rerank_hits uses
    it, in the shard and in LocalSearcher). Gallery local features are cached beside each city's
    versions, <store>/<city>/local-features/<settings id>/, keyed by item key, so every version of the
    city (and every rebuild) shares them and only new items are extracted.

    In a cluster this belongs in the shard that holds the city (services/shard/servicer.py, Search): a
    gallery image's local features (every cell of the block's map at each scale, int8, compressed) are
    about as large as the query's. Verifying in the shard sends the query's features once per shard;
    verifying in the router would pull rerank_k candidates' features per query from the shards, rerank_k
    times the traffic, and the shard already holds the items in memory. So the shard re-ranks its own top
    K and the router merges by the fused score."""

    def __init__(self, store_root: str | Path, model, settings: RerankSettings | None = None):
        self.root = Path(store_root)
        self.extractor = LocalFeatureExtractor(model, settings)  # None: settings_for the model's scales
        self.settings = self.extractor.settings
        self._caches: dict[str, LocalFeatureCache] = {}

    def cache(self, city: str) -> LocalFeatureCache:
        if city not in self._caches:
            self._caches[city] = LocalFeatureCache(self.root / city / "local-features", self.extractor)
        return self._caches[city]

    def prepare(self, gallery, progress=None) -> dict:
        """Extract and cache the local features of every item of a GalleryVersion that lacks them."""
        cache = self.cache(gallery.city)
        extracted = 0
        for item in gallery.items.iter_items():
            if not cache.path(item["key"], item["path"]).exists():
                cache.store(item["key"], item["path"], self.extractor.extract_files([item["path"]])[0])
                extracted += 1
            if progress:
                progress(1)
        files, size = cache.disk_bytes()
        return {
            "city": gallery.city,
            "settings_id": self.extractor.settings_id,
            "extracted": extracted,
            "files": files,
            "bytes": size,
            "bytes_per_image": size / max(files, 1),
        }

    def query_features(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, list[LocalFeatures]]:
        """Global descriptors and local features of query images (one pass when they share it)."""
        return self.extractor.embed_with_local_features(images)
