"""Batched RANSAC over K candidates' correspondences: homography, affine or fundamental matrix."""

from __future__ import annotations

import torch

from vpr.rerank.settings import RerankSettings


def _normaliser(points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(K, n, 2) points, (K, n) mask -> (K, 3, 3) similarity T with T·p centred, mean distance √2."""
    w = mask.float()[..., None]
    count = w.sum(1).clamp(min=1)
    centre = (points * w).sum(1) / count
    spread = (((points - centre[:, None]) ** 2).sum(-1, keepdim=True).sqrt() * w).sum(1) / count
    scale = (2**0.5) / spread.clamp(min=1e-6)
    T = torch.zeros(points.shape[0], 3, 3)
    T[:, 0, 0] = T[:, 1, 1] = scale[:, 0]
    T[:, 0, 2] = -scale[:, 0] * centre[:, 0]
    T[:, 1, 2] = -scale[:, 0] * centre[:, 1]
    T[:, 2, 2] = 1
    return T


def _apply(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(K, 3, 3) × (K, ..., 2) -> (K, ..., 2), with the same T for all of a candidate's points."""
    shape = points.shape
    p = points.reshape(shape[0], -1, 2)
    out = p @ T[:, :2, :2].transpose(1, 2) + T[:, None, :2, 2]
    return out.reshape(shape)


def _design(model: str, p: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear rows A, b with A·h = b for correspondences p -> q (..., s, 2); rows stacked on dim -2."""
    x, y, u, v = p[..., 0], p[..., 1], q[..., 0], q[..., 1]
    one, zero = torch.ones_like(x), torch.zeros_like(x)
    if model == "homography":  # h33 = 1, h = (h11 h12 h13 h21 h22 h23 h31 h32)
        r1 = torch.stack([x, y, one, zero, zero, zero, -x * u, -y * u], -1)
        r2 = torch.stack([zero, zero, zero, x, y, one, -x * v, -y * v], -1)
        return torch.cat([r1, r2], -2), torch.cat([u, v], -1)
    if model == "affine":  # h = (a11 a12 a13 a21 a22 a23)
        r1 = torch.stack([x, y, one, zero, zero, zero], -1)
        r2 = torch.stack([zero, zero, zero, x, y, one], -1)
        return torch.cat([r1, r2], -2), torch.cat([u, v], -1)
    # fundamental, f33 = 1: q^T F p = 0
    rows = torch.stack([u * x, u * y, u, v * x, v * y, v, x, y], -1)
    return rows, -one


def _to_matrix(model: str, h: torch.Tensor) -> torch.Tensor:
    one = torch.ones_like(h[..., :1])
    if model == "affine":
        zero = torch.zeros_like(h[..., :2])
        return torch.cat([h, zero, one], -1).reshape(*h.shape[:-1], 3, 3)
    return torch.cat([h, one], -1).reshape(*h.shape[:-1], 3, 3)


def _errors(model: str, M: torch.Tensor, p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Squared errors of correspondences p -> q (K, n, 2) under models M (K, T, 3, 3) -> (K, T, n):
    transfer error for homography / affine, Sampson distance for fundamental."""
    K, T = M.shape[:2]
    ph = torch.cat([p, torch.ones_like(p[..., :1])], -1).transpose(1, 2)  # K, 3, n
    mp = torch.bmm(M.reshape(K, T * 3, 3), ph).reshape(K, T, 3, -1)  # one bmm per candidate
    a, b, c = mp[:, :, 0], mp[:, :, 1], mp[:, :, 2]
    u, v = q[:, None, :, 0], q[:, None, :, 1]  # K, 1, n
    if model == "fundamental":
        qh = torch.cat([q, torch.ones_like(q[..., :1])], -1).transpose(1, 2)
        mtq = torch.bmm(M.transpose(-1, -2)[..., :2, :].reshape(K, T * 2, 3), qh).reshape(K, T, 2, -1)
        num = (u * a + v * b + c) ** 2
        return num / (a * a + b * b + mtq[:, :, 0] ** 2 + mtq[:, :, 1] ** 2).clamp(min=1e-12)
    c = torch.where(c.abs() < 1e-8, torch.full_like(c, 1e-8), c)
    return (a / c - u) ** 2 + (b / c - v) ** 2


SAMPLE_SIZE = {"homography": 4, "affine": 3, "fundamental": 8}


def ransac(
    p: torch.Tensor,
    q: torch.Tensor,
    mask: torch.Tensor,
    weight: torch.Tensor,
    settings: RerankSettings,
    return_mask: bool = False,
):
    """Batched RANSAC + least-squares refinement. p, q (K, n, 2), mask (K, n) -> inlier counts (K,)."""
    model, s, T = settings.geometry, SAMPLE_SIZE[settings.geometry], settings.hypotheses
    K, n = mask.shape
    # Hartley normalisation per candidate (conditioning of the linear solves)
    Tp, Tq = _normaliser(p, mask), _normaliser(q, mask)
    pn, qn = _apply(Tp, p), _apply(Tq, q)
    w = (mask.float() * weight.clamp(min=1e-3)).clone()
    w[w.sum(1) == 0] = 1.0  # rows without matches: any sample
    generator = torch.Generator().manual_seed(settings.seed)
    # Draws with replacement in proportion to w, by inverting the cumulative weights: the same distribution
    # as torch.multinomial(w, T * s, replacement=True), in less time.
    cumulative = w.cumsum(1)
    u = torch.rand(K, T * s, generator=generator) * cumulative[:, -1:]
    sample = torch.searchsorted(cumulative, u, right=True).clamp_(max=n - 1).reshape(K, T, s)
    sp = pn.gather(1, sample.reshape(K, -1, 1).expand(-1, -1, 2)).reshape(K, T, s, 2)
    sq = qn.gather(1, sample.reshape(K, -1, 1).expand(-1, -1, 2)).reshape(K, T, s, 2)
    A, b = _design(model, sp, sq)
    h, info = torch.linalg.solve_ex(A, b[..., None])
    h = h[..., 0]
    M = _to_matrix(model, h)  # K, T, 3, 3 in normalised coords
    M = _denormalise(model, M, Tp, Tq)
    thr2 = settings.threshold**2
    ok = (info == 0) & torch.isfinite(M).flatten(2).all(-1)
    if settings.preemptive and n > 2 * settings.preemptive and T > settings.preemptive:
        # Preemptive scoring (Nistér 2003): rank all samples on an evenly spaced subset of the matches
        # (they are sorted by similarity), then score only the best `preemptive` samples on all of them.
        sub = torch.linspace(0, n - 1, settings.preemptive).round().long()
        err_sub = _errors(model, M, p[:, sub], q[:, sub])
        score_sub = ((err_sub < thr2) & mask[:, None, sub] & ok[..., None]).sum(-1).float()
        score_sub = score_sub + torch.rand(score_sub.shape, generator=generator) * 0.5  # random tie-break
        top = torch.topk(score_sub, settings.preemptive, dim=1).indices
        M = M.gather(1, top[..., None, None].expand(-1, -1, 3, 3))
        ok = ok.gather(1, top)
    err = _errors(model, M, p, q)  # K, T', n
    inl = (err < thr2) & mask[:, None] & ok[..., None]
    counts = inl.sum(-1)  # K, T
    best = counts.argmax(1)
    best_inliers = inl[torch.arange(K), best]  # K, n
    best_count = counts[torch.arange(K), best]
    Mb = M[torch.arange(K), best]
    for _ in range(settings.refine_steps):
        fitted = _least_squares(model, pn, qn, best_inliers.float(), s)
        if fitted is None:
            break
        Mr = _denormalise(model, fitted[:, None], Tp, Tq)
        err_r = _errors(model, Mr, p, q)[:, 0]
        inl_r = (err_r < thr2) & mask & torch.isfinite(err_r)
        better = inl_r.sum(1) > best_count
        best_inliers = torch.where(better[:, None], inl_r, best_inliers)
        best_count = torch.where(better, inl_r.sum(1), best_count)
        Mb = torch.where(better[:, None, None], Mr[:, 0], Mb)
    return (best_count, best_inliers) if return_mask else best_count


def _denormalise(model: str, M: torch.Tensor, Tp: torch.Tensor, Tq: torch.Tensor) -> torch.Tensor:
    """Model in normalised coordinates -> pixel (cell) coordinates, M (K, T, 3, 3)."""
    if model == "fundamental":  # F = Tq^T Fn Tp
        return Tq.transpose(1, 2)[:, None] @ M @ Tp[:, None]
    return torch.linalg.inv(Tq)[:, None] @ M @ Tp[:, None]  # H = Tq^-1 Hn Tp


def _least_squares(model: str, pn: torch.Tensor, qn: torch.Tensor, w: torch.Tensor, s: int) -> torch.Tensor | None:
    """Weighted linear least squares on all correspondences with weights w (K, n) -> (K, 3, 3)."""
    A, b = _design(model, pn, qn)  # K, r*n, d ; K, r*n
    rows = A.shape[1] // pn.shape[1]
    ww = w.repeat(1, rows)
    At = (A * ww[..., None]).transpose(1, 2)
    AtA = At @ A + 1e-6 * torch.eye(A.shape[-1])
    Atb = At @ b[..., None]
    h, info = torch.linalg.solve_ex(AtA, Atb)
    h = torch.where(((w.sum(1) >= s) & (info == 0))[:, None, None], h, torch.full_like(h, float("nan")))
    M = _to_matrix(model, h[..., 0])
    if model == "fundamental":  # enforce rank 2 (a real epipolar geometry): K small SVDs
        finite = torch.isfinite(M).flatten(1).all(1)
        if finite.any():
            U, S, Vh = torch.linalg.svd(M[finite])
            S = S.clone()
            S[:, 2] = 0
            M = M.clone()
            M[finite] = U @ torch.diag_embed(S) @ Vh
    return M
