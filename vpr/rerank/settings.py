"""Re-ranking settings: what changes local features and scores, and the frozen settings served."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

from vpr.errors import InputError
from vpr.rerank.projection import pca_fingerprint

GEOMETRIES = ("homography", "affine", "fundamental", "none")
ILLUMINATIONS = (None, "clahe", "gamma")
STORAGE_DTYPES = ("int8", "float16", "binary")
KEYPOINT_SCORES = ("norm", "centred")
TRANSFORMS = (None, "center", "sqrt", "center_sqrt")
LOCAL_CODE_VERSION = 1  # hashed into settings ids: bump when extraction semantics change


@dataclass(frozen=True)
class RerankSettings:
    """Everything that changes local features (first block) or scores (second block)."""

    # extraction (part of the cache key)
    block: int = 10  # Lite0 MBConv block whose output is used (10: 112 ch, stride 16)
    long_side: int = 512  # input long side for local features (512: the second pass of the
    # multi-scale 320+512 global descriptor, vpr.multiscale; with a
    # single-scale 320 model it takes a second, partial pass)
    max_keypoints: int | None = None  # keep the N cells with the largest activation norm (None: all)
    extra_keypoints: int | None = None  # the same at the extra scales (None: max_keypoints)
    keypoint_score: str = "norm"  # which cells max_keypoints keeps: "norm" (the largest activation norm) or
    # "centred" (the farthest from the image's mean cell)
    projection: int | None = None  # project unit descriptors on the first N components of the shipped PCA
    # (vpr/rerank/local_pca.npz, vpr.rerank.projection; None: all channels)
    storage: str = "int8"  # "int8" (unit vectors × 127), "float16" or "binary" (signs, 8 a byte)
    # the query's features (never stored) keep every cell, int8 (projected when the gallery's are), whatever
    # the gallery's max_keypoints and storage: an asymmetric match of a full query against compact gallery
    # features (False: the query's are made as the gallery's)
    full_query: bool = False
    transform: str | None = "center"  # before L2: None | "center" (minus the image's mean cell) | "sqrt"
    # (signed square root) | "center_sqrt"
    illumination: str | None = None  # query-side only: None | "clahe" | "gamma" (not in the cache key)
    # verification and scoring
    geometry: str = "fundamental"
    threshold: float = 0.7  # inlier threshold in feature-map cells (Sampson for F)
    hypotheses: int = 512  # RANSAC samples per candidate
    refine_steps: int = 2  # least-squares refits on the inliers of the best sample
    min_matches: int = 8  # fewer mutual matches than this: 0 inliers
    min_similarity: float = 0.0  # mutual matches below this cosine are dropped
    max_matches: int = 128  # at most this many (most similar) mutual matches per candidate
    preemptive: int = 32  # samples pre-scored on this many matches; the best this many kept (0: off)
    fusion_weight: float = 1.0  # score = inliers + fusion_weight * global cosine similarity
    # A candidate overtakes the global first only with more than overtake_ratio × its inliers +
    # overtake_margin (vpr.rerank.reranker.fused_scores); 1 and 0: plain fused order. Chosen on the
    # whole validation suite (bench/bench_suite.py choose), not on one pair.
    overtake_ratio: float = 1.1
    overtake_margin: float = 6.0
    seed: int = 0  # RANSAC sampling seed (deterministic results)
    # further scales (part of the cache key): local features also at these long sides, verified on their
    # own (same block, transform, geometry; threshold `extra_threshold` cells) and their inliers added.
    # (320,): the 320 pass of the global descriptor; two scales are steadier than one.
    extra_scales: tuple[int, ...] = (320,)
    extra_threshold: float = 0.4

    def __post_init__(self):
        if self.geometry not in GEOMETRIES:
            raise InputError(f"geometry must be one of {GEOMETRIES}, got {self.geometry!r}", field="geometry")
        if self.illumination not in ILLUMINATIONS:
            raise InputError(
                f"illumination must be one of {ILLUMINATIONS}, got {self.illumination!r}", field="illumination"
            )
        if self.transform not in TRANSFORMS:
            raise InputError(f"transform must be one of {TRANSFORMS}, got {self.transform!r}", field="transform")
        if self.storage not in STORAGE_DTYPES:
            raise InputError(f"storage must be one of {STORAGE_DTYPES}, got {self.storage!r}", field="storage")
        if self.long_side < 32:
            raise InputError(f"long_side must be >= 32, got {self.long_side}", field="long_side")
        for name in ("max_keypoints", "extra_keypoints"):
            value = getattr(self, name)
            if value is not None and value < 8:
                raise InputError(f"{name} must be None or >= 8, got {value}", field=name)
        if self.keypoint_score not in KEYPOINT_SCORES:
            raise InputError(
                f"keypoint_score must be one of {KEYPOINT_SCORES}, got {self.keypoint_score!r}", field="keypoint_score"
            )
        if self.projection is not None and (self.projection < 8 or self.projection % 8):
            raise InputError(f"projection must be None or a multiple of 8, got {self.projection}", field="projection")
        if self.overtake_ratio < 1 or self.overtake_margin < 0:
            raise InputError(
                f"overtake_ratio must be >= 1 and overtake_margin >= 0, got {self.overtake_ratio}, "
                f"{self.overtake_margin}",
                field="overtake_ratio",
            )
        if self.hypotheses < 1 or self.threshold <= 0:
            raise InputError("hypotheses must be >= 1 and threshold > 0", field="hypotheses")
        extra = tuple(dict.fromkeys(int(x) for x in self.extra_scales if int(x) != self.long_side))
        object.__setattr__(self, "extra_scales", extra)  # the main scale and repeats dropped
        if any(x < 32 for x in extra) or self.extra_threshold <= 0:
            raise InputError(
                f"extra_scales must be long sides >= 32 and extra_threshold > 0, got {extra}, {self.extra_threshold}",
                field="extra_scales",
            )

    def levels(self) -> list[RerankSettings]:
        """One single-scale settings per scale: these, then one per extra scale."""
        extra = self.max_keypoints if self.extra_keypoints is None else self.extra_keypoints
        return [dataclasses.replace(self, extra_scales=(), extra_keypoints=None)] + [
            dataclasses.replace(
                self,
                long_side=side,
                threshold=self.extra_threshold,
                extra_scales=(),
                max_keypoints=extra,
                extra_keypoints=None,
            )
            for side in self.extra_scales
        ]

    def extraction_dict(self) -> dict:
        out = {
            "block": self.block,
            "long_side": self.long_side,
            "max_keypoints": self.max_keypoints,
            "storage": self.storage,
            "transform": self.transform,
        }
        if self.extra_scales:
            out["extra_scales"] = list(self.extra_scales)
        # the compact formats' fields only when set: the full-size settings keep their ids (and caches)
        if self.extra_keypoints is not None and self.extra_scales:
            out["extra_keypoints"] = self.extra_keypoints
        if self.projection is not None:
            out["projection"] = [self.projection, pca_fingerprint()]
        if self.full_query:
            out["full_query"] = True
        if self.keypoint_score != "norm" and (self.max_keypoints is not None or self.extra_keypoints is not None):
            out["keypoint_score"] = self.keypoint_score
        return out

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# Frozen. Extraction and verification (first block, and the geometry and thresholds) were chosen on
# Gardens Point day_left → night_right ONLY; the overtake rule on the whole validation suite
# (bench/bench_suite.py: Gardens Point's three pairs, 27 degraded variants of them, and the synthetic city
# by day, by night, from far and in its repetitive style), as the best mean R@1 among the settings whose
# re-ranked R@1 is nowhere below the global R@1. Nothing is trained.
# - MULTI_SCALE_SETTINGS (the class defaults), what the cluster serves: chosen with bench/tune_rerank_gp.py
#   sweeps for the multi-scale 320+512 global descriptor (vpr.multiscale.DEFAULT_LONG_SIDES) on that pair.
# - SINGLE_SCALE_SETTINGS, for a single-scale 320 descriptor: on that same pair the bench's ablation gave
#   these (local features at 512 px, 0.7 cells) the same R@1 as MULTI_SCALE_SETTINGS in less time per
#   query, since centring and the 320 level added nothing there. The suite measured only the multi-scale
#   settings; these inherit its overtake rule.
MULTI_SCALE_SETTINGS = RerankSettings()
SINGLE_SCALE_SETTINGS = RerankSettings(transform=None, extra_scales=())
# The settings before that choice (local features from the 320 global pass, no centring, 0.4 cells):
# the ablation's re-ranking baseline.
PREVIOUS_SETTINGS = RerankSettings(
    long_side=320, transform=None, threshold=0.4, extra_scales=(), overtake_ratio=1.0, overtake_margin=0.0
)


LOCAL_FEATURE_FORMATS = ("full", "compact")


def settings_for(long_sides: Sequence[int], local_features: str = "full") -> RerankSettings:
    """The frozen settings for a global descriptor at these long sides: MULTI_SCALE_SETTINGS when its passes
    include both of their scales (the local features then cost no pass of their own), else
    SINGLE_SCALE_SETTINGS; with `local_features` "compact", those in the compact gallery format below."""
    if local_features not in LOCAL_FEATURE_FORMATS:
        raise InputError(
            f"unknown local feature format {local_features!r}; allowed: {', '.join(LOCAL_FEATURE_FORMATS)}",
            field="local_features",
        )
    wanted = (MULTI_SCALE_SETTINGS.long_side, *MULTI_SCALE_SETTINGS.extra_scales)
    multi = all(side in tuple(long_sides) for side in wanted)
    base = MULTI_SCALE_SETTINGS if multi else SINGLE_SCALE_SETTINGS
    return base if local_features == "full" else dataclasses.replace(base, **COMPACT_FORMAT)


# The compact gallery format (issue 12, item 3), an option, not served: the gallery keeps its 384 (512 px)
# and 128 (320 px) cells of the largest activation norm as 112-bit sign codes (packed format, about 7.3 KB
# a Gardens Point frame or a 512² crop against 67 and 119 KB), the query every cell at int8 (full_query),
# verification and scoring as served. Chosen with bench/bench_local_storage.py on 8 conditions of the
# validation suite (Gardens Point's three pairs; day_right → night_right at long side 64, day_left →
# night_right at JPEG 20, day_left → day_right right half cut; synthetic night; repetitive day), as the
# smallest worst R@1 loss against the full-size features among the variants within 8 KB measured there
# (2026-12-17): 0.030 (mean −0.006), so it misses "within 0.01 everywhere" and the served default stays
# MULTI_SCALE_SETTINGS. No PCA is in it (the shipped one, vpr.rerank.projection, is a measured lever).
# A cluster opts in with local_features = "compact" ([descriptor], VPR_LOCAL_FEATURES) on every tier.
COMPACT_FORMAT = {"max_keypoints": 384, "extra_keypoints": 128, "storage": "binary", "full_query": True}
COMPACT_SETTINGS = dataclasses.replace(MULTI_SCALE_SETTINGS, **COMPACT_FORMAT)
