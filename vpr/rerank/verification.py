"""Spatial verification: mutual nearest-neighbour matches, then RANSAC inliers, per scale."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from vpr.errors import InputError
from vpr.rerank.features import LocalFeatures
from vpr.rerank.geometry import ransac
from vpr.rerank.settings import MULTI_SCALE_SETTINGS, RerankSettings


def mutual_matches(
    query: torch.Tensor, candidates: torch.Tensor, valid: torch.Tensor, min_similarity: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """query (n, C), candidates (K, m, C) unit rows, valid (K, m) -> for each query cell and candidate:
    index of its nearest candidate cell (K, n), similarity (K, n), and mutual-NN mask (K, n)."""
    # Laid out (K, n, m) so that the per-query-cell argmax reduces along contiguous memory, faster than
    # reducing either dimension of the (K, m, n) product; a mutual match needs only the candidate cell's
    # best similarity (amax, cheaper still), not its argmax.
    S = torch.matmul(query, candidates.transpose(1, 2))  # K, n, m (one batched GEMM)
    if not bool(valid.all()):  # padding columns (unequal counts) lose
        S = S.masked_fill(~valid[:, None, :], -2.0)
    best_q, to_q = S.max(2)  # per query cell: best candidate cell
    best_c = S.amax(1)  # per candidate cell: best similarity
    mutual = best_c.gather(1, to_q) == best_q  # ...and it is this query cell's
    if min_similarity > 0:
        mutual &= best_q > min_similarity
    return to_q, best_q, mutual


def verify(
    query: LocalFeatures,
    candidates: Sequence[LocalFeatures],
    settings: RerankSettings = MULTI_SCALE_SETTINGS,
    details: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Inlier counts (K,) and mutual-match counts (K,) of each candidate against the query, summed over
    the settings' scales (the features' levels, when the query and all candidates have them). A `details`
    dict receives per-candidate diagnostics of the first scale (median inlier displacement in cells)."""
    levels = settings.levels()
    inliers, matches = _verify_one_scale(query, candidates, levels[0], details)
    for i, level in enumerate(levels[1:]):
        if len(query.levels) > i and all(len(c.levels) > i for c in candidates):
            more, _ = _verify_one_scale(query.levels[i], [c.levels[i] for c in candidates], level)
            inliers = inliers + more
    return inliers, matches


def _verify_one_scale(
    query: LocalFeatures, candidates: Sequence[LocalFeatures], settings: RerankSettings, details: dict | None = None
) -> tuple[np.ndarray, np.ndarray]:
    K = len(candidates)
    if K == 0:
        return np.zeros(0), np.zeros(0)
    m = max(c.count for c in candidates)
    C = query.dims
    cand = torch.zeros(K, m, C)
    cxy = torch.zeros(K, m, 2)
    valid = torch.zeros(K, m, dtype=torch.bool)
    for k, c in enumerate(candidates):
        if c.dims != C:
            raise InputError(
                f"candidate local features have {c.dims} channels ({c.descriptors.dtype}), the query "
                f"{C} ({query.descriptors.dtype}): extracted with other settings",
                field="local_features",
            )
        cand[k, : c.count] = c.float_descriptors()
        cxy[k, : c.count] = c.points()
        valid[k, : c.count] = True
    qd, qxy = query.float_descriptors(), query.points()
    to_q, sim, mutual = mutual_matches(qd, cand, valid, settings.min_similarity)
    matches = mutual.sum(1)
    if settings.geometry == "none":
        return matches.numpy().astype(np.float64), matches.numpy()
    # Compact: keep each candidate's `max_matches` most similar mutual matches (RANSAC cost ~ matches).
    keep = max(1, min(settings.max_matches, int(matches.max())))
    top = torch.topk(sim + 4.0 * mutual.float(), keep, dim=1).indices  # mutual ones first
    mutual, sim, to_q = mutual.gather(1, top), sim.gather(1, top), to_q.gather(1, top)
    p = qxy[top]  # K, M, 2 query points
    q = cxy.gather(1, to_q[..., None].expand(-1, -1, 2))  # K, M, 2 matched candidate points
    inliers, inlier_mask = ransac(p, q, mutual, sim, settings, return_mask=True)
    inliers[matches < settings.min_matches] = 0
    if details is not None:
        shift = (q - p).norm(dim=-1).masked_fill(~inlier_mask, float("nan"))
        details["displacement"] = torch.nanmedian(shift, dim=1).values.numpy()
    return inliers.numpy().astype(np.float64), matches.numpy()
