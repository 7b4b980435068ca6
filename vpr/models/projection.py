"""Optional PCA / PCA-whitening projection of global descriptors to a compact dimension.

Fitted with faiss.PCAMatrix and stored as a plain nn.Linear (y = A x + b, b = -A mean), so it lives in
the model's state dict, travels in checkpoints, exports to ONNX, and changes the model id when fitted.
"""

from __future__ import annotations

import faiss
import numpy as np
import torch
from torch import nn

from vpr.errors import InputError

# Whitening divides by sqrt(eigenvalue); this fraction of the largest eigenvalue is added first so
# near-null directions (few samples, duplicated images) do not blow up to noise.
WHITEN_EPS_FRACTION = 1e-4


def make_projection(d_in: int, d_out: int) -> nn.Linear:
    """An unfitted projection: keeps the first d_out coordinates (truncated identity) until fitted."""
    layer = nn.Linear(d_in, d_out)
    with torch.no_grad():
        layer.weight.copy_(torch.eye(d_out, d_in))
        layer.bias.zero_()
    return layer


def check_whiten(whiten: float) -> float:
    if not isinstance(whiten, (int, float, np.number)) or not 0 <= whiten <= 1:
        raise InputError(
            f"whiten must be a fraction from 0 (plain PCA) to 1 (whitening), got {whiten!r}", field="whiten"
        )
    return float(whiten)


def fit_pca(descriptors: np.ndarray, dim: int, whiten: float) -> tuple[np.ndarray, np.ndarray]:
    """Return (A (dim x d_in), b (dim,)) with y = A x + b. `whiten` is the fraction of a whitening: each
    component is divided by (eigenvalue + ε)^(whiten / 2), so 0 (False) is plain PCA and 1 (True) whitens."""
    x = np.ascontiguousarray(np.asarray(descriptors, dtype=np.float32))
    if x.ndim != 2:
        raise InputError(f"descriptors must be a 2-D array (n, d), got shape {x.shape}", field="descriptors")
    n, d_in = x.shape
    if not 0 < dim <= d_in:
        raise InputError(f"projection dim must be in 1..{d_in}, got {dim}", field="dim")
    if n <= dim:
        raise InputError(
            f"fitting a {dim}-d projection needs more than {dim} descriptors, got {n}", field="descriptors"
        )
    if not np.isfinite(x).all():
        raise InputError("descriptors contain NaN or infinity", field="descriptors")
    whiten = check_whiten(whiten)
    pca = faiss.PCAMatrix(d_in, dim, -whiten / 2)
    pca.max_points_per_d = max(1000, n // d_in + 1)  # use every sample we were given
    pca.train(x)
    if whiten:
        eig = faiss.vector_to_array(pca.eigenvalues)
        pca.epsilon = float(max(eig.max(), 0.0)) * WHITEN_EPS_FRACTION
        pca.prepare_Ab()  # recompute A, b with the regularised eigenvalues
    a = faiss.vector_to_array(pca.A).reshape(dim, d_in).astype(np.float32)
    b = faiss.vector_to_array(pca.b).astype(np.float32)
    # An eigenvector's sign is arbitrary, and the one the solver returns changed between runs on the same
    # rows here (60 of 768 components flipped): each row's largest weight is made positive, so that a fit of
    # the same rows is the same projection in every process (distances are the same either way).
    signs = np.where(a[np.arange(dim), np.abs(a).argmax(axis=1)] < 0, -1, 1).astype(np.float32)
    a *= signs[:, None]
    b *= signs
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise InputError("PCA produced non-finite weights (degenerate descriptors?)", field="descriptors")
    return a, b
