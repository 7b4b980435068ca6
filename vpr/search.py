"""Search: query descriptors against one or more city galleries, predictions with everything a user sees.

This is the logic behind `vpr search`, the Python API, and (over the network) the shard and
router services: they call `predictions_for` and `merge_top_k` rather than re-implementing them.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from typing import NamedTuple

import numpy as np

from vpr.calibration import Calibration, calibration_for
from vpr.errors import InputError, NotFoundError
from vpr.gallery.merge import merge_top_k
from vpr.gallery.partitions import partitions_of
from vpr.gallery.store import GalleryStore, GalleryVersion
from vpr.geo import check_lat_lng
from vpr.rerank import RERANK_CONFIDENCE_TEMPERATURE, rerank
from vpr.sequence import SequenceOptions
from vpr.sequence_gallery import Verified, sequence_city
from vpr.views import cut_queries
from vpr.voting import check_ranking, place_key, split_views, vote

MAX_K = 100
# Confidence temperature in squared-L2 units: a gap of 0.1 between two candidates' distances
# makes the nearer one e (≈2.7) times as likely.
CONFIDENCE_TEMPERATURE = 0.1
# Sequence scores are in local standard deviations (vpr.sequence): a line 0.25 better than another makes
# its end e times as likely. Uncalibrated.
SEQUENCE_CONFIDENCE_TEMPERATURE = 0.25


@dataclass(frozen=True)
class SearchOptions:
    k: int = 10
    center: tuple[float, float] | None = None  # (lat, lng); the radius filter needs both
    radius_m: float | None = None
    cities: tuple[str, ...] = ()
    precision: int = 5
    rerank_k: int = 0  # > 0: re-rank the top max(k, rerank_k) per city by spatial verification (vpr.rerank)
    # "distance": predictions in ascending distance (or fused score when re-ranked); "voting": each query is
    # several views (vpr.views) whose top-k vote for places (vpr.voting), predictions in vote order.
    ranking: str = "distance"

    def __post_init__(self):
        check_ranking(self.ranking)
        if not 1 <= self.k <= MAX_K:
            raise InputError(f"{self.k} is not allowed; k is 1 to {MAX_K}", field="k")
        if not 0 <= self.rerank_k <= MAX_K:
            raise InputError(f"{self.rerank_k} is not allowed; rerank_k is 0 (off) to {MAX_K}", field="rerank_k")
        if not 0 <= self.precision <= 5:
            raise InputError(
                f"{self.precision} is not allowed; precision is 0 (fastest) to 5 (most accurate)", field="precision"
            )
        if self.radius_m is not None and not (self.radius_m > 0 and math.isfinite(self.radius_m)):
            raise InputError(f"{self.radius_m} is not allowed; radius is metres > 0", field="radius_m")
        if self.center is not None:
            check_lat_lng(*self.center)

    @property
    def geo_filter(self) -> tuple[tuple[float, float], float] | None:
        if self.center is None or self.radius_m is None:
            return None
        return self.center, self.radius_m

    @property
    def candidates(self) -> int:
        """Hits fetched per city: with re-ranking, every returned prediction has been verified."""
        return max(self.k, self.rerank_k)


class QueryLocalFeatures(NamedTuple):
    """The queries' local features for re-ranking, one per query, and the settings that made them."""

    features: list  # vpr.rerank.LocalFeatures
    settings_id: str


class Hit(NamedTuple):
    """One city's search result before it becomes a Prediction (or a vpr.v1 Hit on the wire)."""

    distance: float
    gallery: GalleryVersion
    position: int
    score: float | None = None  # re-ranked: the fused score (vpr.rerank.reranker.fused_scores)
    inliers: int | None = None
    sequence_score: float | None = None  # sequence search (vpr.sequence): −mean enhanced difference of the line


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
    confidence: int  # 0–100, see confidences(): calibrated when the model id has a calibration
    metro: str  # nearest POI: "Porta Nuova a 1.25 Km"
    poi_name: str
    poi_distance_m: float | None
    image_path: str
    pano_path: str
    gallery_version: str
    rerank_score: float | None = None  # set when re-ranked: predictions are then in descending score
    inliers: int | None = None
    verified: bool | None = None  # re-ranking asked: whether spatial verification scored this one
    # The query's flag, the same on each of its predictions (a query's result is a plain list): True when
    # its best distance lies beyond the calibrated no-match distance, None when the model is uncalibrated.
    no_match: bool | None = None
    # Sequence search (vpr.sequence): the score of the best line through the frames ending at this one;
    # predictions are then in descending sequence score.
    sequence_score: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def confidences(
    distances: list[float], scores: list[float] | None = None, calibration: Calibration | None = None
) -> list[int]:
    """0–100 per candidate.

    With a `calibration` (vpr.calibration: the descriptor model's fitted logistic model), the calibrated
    probability that the candidate is the query's place, from its distance and its gap to the query's 10th
    candidate: low for every candidate of a query whose candidates all lie far, or close together. Without
    one (a model id nobody calibrated), the
    uncalibrated softmax over the returned candidates, 100·exp(−dᵢ/T) / Σⱼ exp(−dⱼ/T) with
    T = CONFIDENCE_TEMPERATURE: it compares candidates of one query, not queries with each other.
    Re-ranked candidates (`scores` given) use their fused scores in either case:
    100·exp(sᵢ/Tₛ)/Σⱼexp(sⱼ/Tₛ), Tₛ = vpr.rerank.RERANK_CONFIDENCE_TEMPERATURE (in inliers), since the
    calibration was fitted on global distances.
    """
    if not distances:
        return []
    if scores is None and calibration is not None:
        return [int(round(x)) for x in 100 * calibration.probabilities(distances)]
    if scores is not None:
        values = np.asarray(scores, np.float64) / RERANK_CONFIDENCE_TEMPERATURE
    else:
        values = -np.asarray(distances, np.float64) / CONFIDENCE_TEMPERATURE
    weights = np.exp(values - values.max())
    return [int(round(x)) for x in 100 * weights / weights.sum()]


def sequence_confidences(scores: list[float]) -> list[int]:
    """0–100 per candidate of a sequence search: the softmax of the sequence scores at temperature
    SEQUENCE_CONFIDENCE_TEMPERATURE. Uncalibrated, like the distance softmax: it compares one frame's
    candidates, not frames or queries with each other."""
    values = np.asarray(scores, np.float64) / SEQUENCE_CONFIDENCE_TEMPERATURE
    weights = np.exp(values - values.max())
    return [int(round(x)) for x in 100 * weights / weights.sum()]


def no_match(distances: list[float], calibration: Calibration | None) -> bool | None:
    """Whether a query's candidates hold no match: its best global distance lies beyond the calibration's
    d₀ (vpr.calibration). None without a calibration. Re-ranked hits still carry their global distances,
    so a re-ranked query is judged the same way."""
    return None if calibration is None else calibration.no_match(distances)


def rerank_hits(reranker, query, hits: list[Hit], k: int, extract_missing: bool = True) -> list[Hit]:
    """One city's hits (ascending distance) -> the first `k` re-ranked by spatial verification, best
    first, with score and inliers. `reranker` is a vpr.rerank.GalleryReranker (the gallery's cached
    local features); `query` the query's LocalFeatures. The shard and the local searcher both call this.

    Without `extract_missing`, candidates whose features are not cached yet are not extracted here:
    the first `k` come back in global order, unverified (no score), rather than late."""
    top = hits[:k]
    if not top:
        return []
    items = top[0].gallery.items.items_at([hit.position for hit in top])
    features = reranker.cache(top[0].gallery.city).get_many(
        [item["key"] for item in items], [item["path"] for item in items], extract=extract_missing
    )
    if features is None:
        return top
    result = rerank(query, features, [hit.distance for hit in top], reranker.settings)
    return [top[i]._replace(score=float(result.scores[i]), inliers=int(result.inliers[i])) for i in result.order]


def verified_lists(per_city: list[list], is_verified=lambda hit: hit.score is not None) -> bool:
    """Whether every city's (re-ranked) list was verified. A city whose gallery features were not ready
    answers unverified, in distance order; fused scores and bare distances do not compare, so the merged
    answer is then the global ranking, each hit keeping its verified flag. The router merges the same way."""
    return all(not row or is_verified(row[0]) for row in per_city)


def merge_hits(per_city: list[list[Hit]], k: int, reranked: bool) -> list[Hit]:
    """Exact top-k over the cities: by descending score when re-ranked and verified, else by distance."""
    if reranked and verified_lists(per_city):
        return merge_top_k(per_city, k, lambda hit: -hit.score)
    return merge_top_k(by_distance(per_city, reranked), k, lambda hit: hit.distance)


def by_distance(per_city: list[list], reranked: bool) -> list[list]:
    """Each city's list in distance order: a re-ranked list comes in score order."""
    return [sorted(row, key=lambda hit: hit.distance) for row in per_city] if reranked else per_city


def predictions_for(hits: list[Hit], rerank: bool = False, calibration: Calibration | None = None) -> list[Prediction]:
    """Turn merged hits into predictions with metadata and nearest POI; `rerank`: re-ranking was asked
    for, so each prediction says whether it was verified; `calibration`: the descriptor model's (confidences)."""
    reranked = bool(hits) and all(hit.score is not None for hit in hits)
    distances = [hit.distance for hit in hits]
    if hits and all(hit.sequence_score is not None for hit in hits):
        scores = sequence_confidences([hit.sequence_score for hit in hits])
    else:
        scores = confidences(distances, [hit.score for hit in hits] if reranked else None, calibration)
    flag = no_match(distances, calibration)
    predictions = []
    for rank, (hit, confidence) in enumerate(zip(hits, scores), start=1):
        distance, gallery, position, score, inliers = hit.distance, hit.gallery, hit.position, hit.score, hit.inliers
        item = gallery.items.item(position)
        poi = gallery.pois.nearest(item["lat"], item["lng"])
        predictions.append(
            Prediction(
                rank=rank,
                city=gallery.city,
                item_key=item["key"],
                pano_id=item["pano_id"],
                crop_index=item["crop_index"],
                heading=item["heading"],
                lat=item["lat"],
                lng=item["lng"],
                date=item["date"],
                distance=round(distance, 6),
                confidence=confidence,
                metro=poi.label if poi else "",
                poi_name=poi.name if poi else "",
                poi_distance_m=round(poi.distance_m, 1) if poi else None,
                image_path=item["path"],
                pano_path=item["pano_path"],
                gallery_version=gallery.version,
                rerank_score=None if score is None else round(score, 4),
                inliers=inliers,
                verified=(score is not None) if rerank else None,
                no_match=flag,
                sequence_score=None if hit.sequence_score is None else round(hit.sequence_score, 4),
            )
        )
    return predictions


class LocalSearcher:
    """Searches every (or the named) city gallery of a store in this process. `reranker` (a callable
    returning the vpr.rerank.GalleryReranker, so the model loads only when re-ranking is asked for);
    `calibrations` ({model id: vpr.calibration.Calibration}, default the packaged ones)."""

    def __init__(self, store: GalleryStore, embedder, reranker=None, calibrations=None):
        self.store = store
        self.embedder = embedder
        self.reranker = reranker
        self.calibrations = calibrations
        self._galleries: dict[str, list[GalleryVersion]] = {}

    def partitions(self, city: str) -> list[GalleryVersion]:
        """The city's current version: whole, or one GalleryVersion per partition of a split city, searched
        and merged as the cluster's partition shards are (each with its own index)."""
        current = self.store.current_version(city)
        cached = self._galleries.get(city)
        if cached is None or cached[0].version != current:
            count = partitions_of(self.store.manifest(city, current))  # the manifest alone says the split
            cached = (
                [self.store.open(city, current)]
                if count == 1
                else [self.store.open(city, current, p) for p in range(count)]
            )
            self._galleries[city] = cached
        return cached

    def gallery(self, city: str) -> GalleryVersion:
        """The city's current version, whole (a sequence is searched over a whole city's order)."""
        parts = self.partitions(city)
        return parts[0] if len(parts) == 1 else self.store.open(city, parts[0].version)

    def cities(self, wanted: tuple[str, ...] = ()) -> list[str]:
        available = self.store.cities()
        unknown = [c for c in wanted if c not in available]
        if unknown:
            raise NotFoundError(
                f"unknown city {unknown[0]!r}; cities: {', '.join(available) or 'none'}", field="cities"
            )
        if not available:
            raise NotFoundError(f"the gallery store {self.store.root} holds no city yet", field="cities")
        return list(wanted) or available

    def search_descriptors(
        self,
        descriptors: np.ndarray,
        options: SearchOptions,
        local: QueryLocalFeatures | None = None,
        views: list[int] | None = None,
    ) -> list[list[Prediction]]:
        """Top-k per query. With options.ranking == "voting" the descriptors are views: query i is the next
        `views[i]` of them (vpr.views cut them), and its answer their vote (vpr.voting)."""
        check_views(options, views, len(descriptors))
        reranker = checked_reranker(options, local, len(descriptors), self.reranker)
        rerank = reranker is not None
        per_city = [
            search_city(part, descriptors, self.embedder.model_id, options, reranker, local)
            for city in self.cities(options.cities)
            for part in self.partitions(city)
        ]
        calibration = calibration_for(self.embedder.model_id, self.calibrations)
        merged = [merge_hits([city[q] for city in per_city], options.k, rerank) for q in range(len(descriptors))]
        if views is not None:
            merged = [vote(group, options.k, hit_place) for group in split_views(merged, views)]
        return [predictions_for(hits, rerank, calibration) for hits in merged]

    def search_sequence(
        self,
        descriptors: np.ndarray,
        options: SearchOptions,
        sequence: SequenceOptions,
        thumbs=None,
        local: QueryLocalFeatures | None = None,
    ) -> list[list[Prediction]]:
        """The frames' descriptors, in their order, searched as one sequence (vpr.sequence): per frame, the
        top-k places by sequence score, merged over the cities by that score. `thumbs` (vpr.pixels, one per
        frame) adds raw-pixel differences where the city holds thumbnails (sequence.pixels says when).
        Re-ranked (options.rerank_k, `local` one per frame), each frame's candidates are verified first."""
        check_sequence_options(options)
        reranker = checked_reranker(options, local, len(descriptors), self.reranker)
        per_city = [
            sequence_search_city(
                self.gallery(city), descriptors, self.embedder.model_id, options, sequence, thumbs, reranker, local
            )
            for city in self.cities(options.cities)
        ]
        return [
            predictions_for(merge_sequence_hits([city[f] for city in per_city], options.k))
            for f in range(len(descriptors))
        ]

    def search_images(self, images: list[np.ndarray], options: SearchOptions) -> list[list[Prediction]]:
        """Pixels in; with ranking=voting each image is cut into its views first (vpr.views)."""
        if options.ranking == "voting":
            pixels, views = cut_queries(images)
            return self.search_descriptors(self.embedder.embed_pixels(pixels), options, views=views)
        return self.search_descriptors(self.embedder.embed_pixels(images), options)


def hit_place(hit: Hit) -> tuple:
    """The place a library Hit is of (vpr.voting.place_key), as the router reads it from a vpr.v1 Hit."""
    item = hit.gallery.items.item(hit.position)
    return place_key(hit.gallery.city, item["pano_id"], item["lat"], item["lng"])


def check_views(options: SearchOptions, views: list[int] | None, descriptors: int) -> None:
    """Voting needs each query's view count, and only voting takes one."""
    if (options.ranking == "voting") != (views is not None):
        raise InputError("ranking=voting searches views: give each query's view count, and only then", field="views")
    if views is not None and (sum(views) != descriptors or min(views, default=1) < 1):
        raise InputError(f"{descriptors} views cannot form queries of {views} views", field="views")


def search_city(
    gallery: GalleryVersion,
    descriptors: np.ndarray,
    model_id: str,
    options: SearchOptions,
    reranker=None,
    local: QueryLocalFeatures | None = None,
    extract_missing: bool = True,
) -> list[list[Hit]]:
    """One city's top-k per query: faiss over `options.candidates`, then (with a reranker) spatial
    verification of those, best first (rerank_hits says what `extract_missing` does). The shard's
    Search and LocalSearcher both run exactly this."""
    geo = options.geo_filter
    found = gallery.search(
        descriptors,
        options.candidates,
        model_id,
        center=geo[0] if geo else None,
        radius_m=geo[1] if geo else None,
        precision=options.precision,
    )
    rows = [[Hit(d, gallery, p) for d, p in row] for row in found]
    if reranker is None:
        return [row[: options.k] for row in rows]
    return [
        rerank_hits(reranker, q, row, options.candidates, extract_missing)[: options.k]
        for q, row in zip(local.features, rows)
    ]


def sequence_search_city(
    gallery: GalleryVersion,
    descriptors: np.ndarray,
    model_id: str,
    options: SearchOptions,
    sequence: SequenceOptions,
    thumbs=None,
    reranker=None,
    local: QueryLocalFeatures | None = None,
    extract_missing: bool = True,
) -> list[list[Hit]]:
    """One city's per-frame top-k by sequence score (vpr.sequence_gallery), as Hits with sequence_score.
    With a reranker, each frame's top options.rerank_k candidates are spatially verified first (search_city,
    so exactly as a single image's; a frame whose candidates' features are not cached and may not be
    extracted stays unverified), and their inliers tilt the difference matrix (vpr.sequence)."""
    verified = None
    if reranker is not None:
        verifying = replace(options, k=options.rerank_k)
        verified = [
            frame_verified(row)
            for row in search_city(gallery, descriptors, model_id, verifying, reranker, local, extract_missing)
        ]
    rows = sequence_city(
        gallery, descriptors, model_id, options.k, sequence, options.geo_filter, options.precision, thumbs, verified
    )
    return [[Hit(h.distance, gallery, h.position, sequence_score=h.sequence_score) for h in row] for row in rows]


def frame_verified(row: list[Hit]) -> Verified | None:
    """A frame's re-ranked hits as the sequence search's evidence; None when they came back unverified."""
    if not row or row[0].score is None:
        return None
    return Verified(np.array([hit.position for hit in row], np.int64), np.array([hit.inliers for hit in row]))


def merge_sequence_hits(per_city: list[list[Hit]], k: int) -> list[Hit]:
    """One frame's top-k over the cities, by descending sequence score (each city's list comes so)."""
    return merge_top_k(per_city, k, lambda hit: -hit.sequence_score)


def check_sequence_options(options: SearchOptions) -> None:
    """Sequence search ranks by its own line scores (re-ranking only feeds them), not by votes."""
    if options.ranking != "distance":
        raise InputError("sequence search ranks by its own scores; allowed: ranking=distance", field="ranking")


def checked_reranker(options: SearchOptions, local: QueryLocalFeatures | None, queries: int, reranker_factory):
    """The GalleryReranker `reranker_factory()` gives when `options` ask for re-ranking (else None),
    once the queries' local features are checked: one per query, made with the reranker's settings."""
    if not needs_local_features(options, local, queries):
        return None
    if reranker_factory is None:
        raise InputError("re-ranking is not configured here", field="rerank")
    reranker = reranker_factory()
    if local.settings_id != reranker.extractor.settings_id:
        raise InputError(
            f"query local features were extracted with {local.settings_id}; this gallery is "
            f"verified with {reranker.extractor.settings_id}",
            field="local_features",
        )
    return reranker


def needs_local_features(options: SearchOptions, local: QueryLocalFeatures | None, queries: int) -> bool:
    """True when `options` ask for re-ranking; then `local` must hold one feature set per query."""
    if not options.rerank_k:
        return False
    if local is None or len(local.features) != queries:
        have = 0 if local is None else len(local.features)
        raise InputError(
            f"re-ranking needs the local features of each of the {queries} queries, got {have}", field="local_features"
        )
    return True


EVAL_RETRY_DELAYS_S = (0.5, 1.0, 2.0, 4.0)


def until_complete(attempt, is_complete, delays_s=EVAL_RETRY_DELAYS_S):
    """`attempt()`, repeated after each delay while `is_complete(result)` is false; (result, complete).

    For evaluations over a cluster: a shard that missed its deadline (busy, say, extracting a new city's
    local features) answers on a retry, instead of its queries silently counting as misses."""
    result = attempt()
    for delay in delays_s:
        if is_complete(result):
            return result, True
        time.sleep(delay)
        result = attempt()
    return result, is_complete(result)
