"""Re-ranking of global candidates by spatial verification on the backbone's own feature maps.

    from vpr.rerank import LocalFeatureExtractor, rerank
    extractor = LocalFeatureExtractor(model)                  # block 10 of the global model's Lite0
    query = extractor.extract([query_pixels])[0]              # LocalFeatures
    gallery = [extractor.extract([p])[0] for p in candidates] # or LocalFeatureCache(...).get_many(...)
    result = rerank(query, gallery, global_distances)         # RerankResult: order, scores, inliers

How it works (all of it batched in torch over the K candidates, no per-candidate Python loop):
1. Local features = an intermediate Lite0 block's activations (block 10: 112 channels, stride 16),
   one per feature-map cell, L2-normalised (MULTI_SCALE_SETTINGS also centre them: minus the image's
   mean cell); optionally only the `max_keypoints` strongest cells (by the activation norm). At 512 px;
   MULTI_SCALE_SETTINGS, what the cluster serves with its multi-scale 320+512 descriptor, add 320 px
   (`extra_scales`, kept as the LocalFeatures' `levels`), each scale verified on its own and their
   inliers added. Stored as int8
   (unit vectors × 127) plus the cell coordinates (npz). COMPACT_SETTINGS, an option (not served: it
   loses R@1, README "Re-ranking and evaluation"), store the gallery's 384 + 128 strongest cells as
   112-bit sign codes in a packed format (about 7 KB a 512² crop) while the query keeps every cell at
   int8 (`full_query`); `projection` (a PCA shipped as local_pca.npz, vpr.rerank.projection) and
   `keypoint_score` are further levers bench/bench_local_storage.py measures.
2. Matches = mutual nearest neighbours between the query's cells and each candidate's cells (cosine).
3. Geometry = RANSAC over all K candidates at once: `hypotheses` minimal samples per candidate drawn from
   its matches (weighted by match similarity), a model per sample from a batched linear solve (homography:
   4 points, affine: 3, fundamental: 8 with f33 = 1), inliers counted for every sample in one tensor op,
   the best model refined by weighted least squares on its inliers (LO-RANSAC), inliers counted again.
4. Score = inliers + fusion_weight × global cosine similarity; candidates are re-sorted by it.

When the extractor's resolutions are among the global descriptor's input sizes (the model's input size,
or an Embedder's long sides: MULTI_SCALE_SETTINGS take local features at 512 and
320 px from the two passes of the multi-scale 320+512 descriptor) and its block lies on the global model's
path, the query's local features are a by-product of the global forward passes (`embed_with_local_features`),
so a re-ranked search costs no extra forward pass (vpr.forward: in ONNX Runtime the export outputs the
block's map beside the descriptor). With the single-scale 320 model, SINGLE_SCALE_SETTINGS' 512 px features
take a second, partial pass (to block 10 at 512 px). `settings_for` picks the frozen settings by the
global descriptor's scales.

Modules: settings (RerankSettings, the frozen settings), features (LocalFeatures, made from a block's
map, and their file formats), projection (the shipped PCA), extractor (LocalFeatureExtractor), cache (LocalFeatureCache), geometry (batched RANSAC),
verification (mutual matches, then RANSAC, per scale) and reranker, which joins them (rerank,
GalleryReranker). Their public names are re-exported here: import them from vpr.rerank.
"""

from vpr.rerank.cache import LocalFeatureCache
from vpr.rerank.extractor import LocalFeatureExtractor
from vpr.rerank.features import LocalFeatures, features_from_map, normalize_illumination
from vpr.rerank.geometry import SAMPLE_SIZE, ransac
from vpr.rerank.reranker import RERANK_CONFIDENCE_TEMPERATURE, GalleryReranker, RerankResult, global_similarity, rerank
from vpr.rerank.settings import (
    COMPACT_SETTINGS,
    GEOMETRIES,
    ILLUMINATIONS,
    LOCAL_CODE_VERSION,
    MULTI_SCALE_SETTINGS,
    PREVIOUS_SETTINGS,
    SINGLE_SCALE_SETTINGS,
    STORAGE_DTYPES,
    TRANSFORMS,
    RerankSettings,
    settings_for,
)
from vpr.rerank.verification import mutual_matches, verify

__all__ = [
    "COMPACT_SETTINGS",
    "GEOMETRIES",
    "ILLUMINATIONS",
    "LOCAL_CODE_VERSION",
    "MULTI_SCALE_SETTINGS",
    "PREVIOUS_SETTINGS",
    "SINGLE_SCALE_SETTINGS",
    "STORAGE_DTYPES",
    "TRANSFORMS",
    "RerankSettings",
    "settings_for",
    "LocalFeatures",
    "features_from_map",
    "normalize_illumination",
    "LocalFeatureExtractor",
    "LocalFeatureCache",
    "SAMPLE_SIZE",
    "ransac",
    "mutual_matches",
    "verify",
    "RERANK_CONFIDENCE_TEMPERATURE",
    "GalleryReranker",
    "RerankResult",
    "global_similarity",
    "rerank",
]
