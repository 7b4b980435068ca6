"""Aggregation layers: feature map (N, C, h, w) -> global descriptor (N, D).

All are written with shape-agnostic tensor ops only (mean over dims, bmm, flatten), no Python logic on
sizes, so the whole model traces to ONNX with dynamic batch/height/width.
"""

from __future__ import annotations

import faiss
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vpr.errors import InputError

POOLINGS = ("gem", "netvlad", "cmap")


class L2Norm(nn.Module):
    """L2-normalise along `dim` (channels for maps, features for vectors)."""

    def __init__(self, dim: int = 1):
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(x, p=2.0, dim=self.dim)


class GeM(nn.Module):
    """Generalised mean pooling (Radenovic et al.): (mean x^p)^(1/p), p learnable (p=1 avg, p->inf max).
    Same maths as CosPlace/deep-vg (clamp at eps, p init 3), but a mean over (h, w) replaces their
    avg_pool2d(kernel=(h, w)), whose kernel would be frozen to one size by ONNX tracing."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.p = nn.Parameter(torch.ones(1) * p)
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.clamp(min=self.eps).pow(self.p).mean(dim=(-2, -1)).pow(1.0 / self.p)

    def extra_repr(self) -> str:
        return f"p={self.p.detach().flatten()[0].item():.4f}, eps={self.eps}"


class CMAP(nn.Module):
    """Chained Max-then-Average Pooling. Definition used here: a local k x k max-pool (stride 1, "same"
    padding, so the map keeps its size) followed by global average pooling. The local max makes each
    location report the strongest response in its neighbourhood (tolerant to small shifts, like MAC),
    the global mean then aggregates evidence over the whole image (like SPoC). k=1 is plain average
    pooling; k >= map size approaches MAC. No parameters."""

    def __init__(self, kernel: int = 3):
        super().__init__()
        if kernel < 1 or kernel % 2 == 0:
            raise InputError(f"CMAP kernel must be an odd positive integer, got {kernel}", field="cmap_kernel")
        self.kernel = kernel

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.kernel > 1:
            x = F.max_pool2d(x, self.kernel, stride=1, padding=self.kernel // 2)
        return x.mean(dim=(-2, -1))

    def extra_repr(self) -> str:
        return f"kernel={self.kernel}"


class NetVLAD(nn.Module):
    """NetVLAD (Arandjelovic et al.) with K clusters: soft-assignment by a bias-free 1x1 conv, residuals
    to learnable centroids, intra-normalisation then global L2. Parameter names (conv.weight K x C x 1 x 1,
    centroids K x C) match the deep-vg benchmark. The input is expected L2-normalised per location
    (ModelConfig.l2_before), as in the original."""

    def __init__(self, clusters: int = 64, dim: int = 128):
        super().__init__()
        self.clusters, self.dim = clusters, dim
        self.conv = nn.Conv2d(dim, clusters, kernel_size=1, bias=False)
        self.centroids = nn.Parameter(torch.rand(clusters, dim))
        self.alpha = 0.0  # set by init_from_features; informational

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        assign = F.softmax(self.conv(x).flatten(2), dim=1)  # N, K, hw
        feats = x.flatten(2)  # N, C, hw
        # sum_i a_ki (x_i - c_k) = (A X^T)_k - (sum_i a_ki) c_k ; one bmm instead of a K-loop
        vlad = torch.bmm(assign, feats.transpose(1, 2)) - assign.sum(-1, keepdim=True) * self.centroids
        vlad = F.normalize(vlad, p=2.0, dim=2)  # intra-normalisation
        return F.normalize(vlad.flatten(1), p=2.0, dim=1)

    @torch.no_grad()
    def init_from_features(
        self, features: np.ndarray, *, normalize: bool = False, niter: int = 100, seed: int = 1234
    ) -> None:
        """Original NetVLAD init: k-means (faiss) on local descriptors -> centroids; the assignment conv
        gets alpha * normalised centroids, alpha = -log(0.01) / mean(top1 - top2 dot products), i.e. an
        average descriptor is 100x more assigned to its nearest centroid than to the second nearest.
        `features` (M, C) or (N, C, h, w) must look like what this layer sees at run time (already
        L2-normalised when the model normalises before pooling), or pass normalize=True."""
        x = np.asarray(features, dtype=np.float32)
        if x.ndim == 4:
            x = x.transpose(0, 2, 3, 1).reshape(-1, x.shape[1])
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise InputError(
                f"NetVLAD init needs features of shape (M, {self.dim}) or (N, {self.dim}, h, w), "
                f"got {tuple(np.shape(features))}",
                field="features",
            )
        if x.shape[0] < self.clusters or not np.isfinite(x).all():
            raise InputError(
                f"NetVLAD init needs at least {self.clusters} finite descriptors, got {x.shape[0]}", field="features"
            )
        if normalize:
            x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
        x = np.ascontiguousarray(x)
        kmeans = faiss.Kmeans(self.dim, self.clusters, niter=niter, seed=seed, verbose=False)
        kmeans.train(x)
        centroids = kmeans.centroids.astype(np.float32)
        unit = centroids / np.maximum(np.linalg.norm(centroids, axis=1, keepdims=True), 1e-12)
        dots = unit @ x.T  # K, M
        # K=1 has no second-nearest centroid: use a unit gap (alpha = log 100, a soft assignment anyway)
        top2 = -np.partition(-dots, 1, axis=0)[:2] if self.clusters > 1 else np.stack([dots[0], dots[0] - 1])
        gap = float(np.mean(top2[0] - top2[1]))
        if not np.isfinite(gap) or gap <= 0:
            raise InputError(
                "NetVLAD init: descriptors do not separate into clusters (zero top-2 gap)", field="features"
            )
        self.alpha = float(-np.log(0.01) / gap)
        # copy_ in place: keeps optimiser references valid and bumps the version counters the model id watches
        self.centroids.copy_(torch.from_numpy(centroids))
        self.conv.weight.copy_(torch.from_numpy(self.alpha * unit)[:, :, None, None])


def build_pooling(name: str, channels: int, *, clusters: int = 64, cmap_kernel: int = 3) -> tuple[nn.Module, int]:
    """Return (module, output dim) for a pooling name in POOLINGS."""
    if name == "gem":
        return GeM(), channels
    if name == "cmap":
        return CMAP(cmap_kernel), channels
    if name == "netvlad":
        return NetVLAD(clusters, channels), clusters * channels
    raise InputError(f"unknown pooling {name!r}; allowed: {', '.join(POOLINGS)}", field="pooling")
