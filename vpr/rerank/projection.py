"""The PCA of local descriptors shipped with the package (local_pca.npz), for compact gallery features.

Fitted by scripts/fit_local_pca.py on one synthetic training city (vpr.training.synthetic_data, seed 1000),
never a benchmark's gallery or queries; the file names its fit data. Its hash is part of the settings id
of every settings that project (RerankSettings.projection), so a refit never reads old cached features."""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import numpy as np

from vpr.errors import InputError

PCA_PATH = Path(__file__).with_name("local_pca.npz")


@functools.cache
def _load(path: str) -> tuple[np.ndarray, np.ndarray, str, str]:
    data = Path(path).read_bytes()
    with np.load(path) as z:
        mean, components = z["mean"].astype(np.float32), z["components"].astype(np.float32)
        fitted_on = str(z["fitted_on"])
    return mean, components, fitted_on, hashlib.sha256(data).hexdigest()[:12]


def pca_projection(dims: int, path: str | Path = PCA_PATH) -> tuple[np.ndarray, np.ndarray]:
    """(mean (C,), the first `dims` components (dims, C)) of the shipped PCA."""
    mean, components, _, _ = _load(str(path))
    if not 0 < dims <= len(components):
        raise InputError(f"the shipped PCA has {len(components)} components, asked for {dims}", field="projection")
    return mean, components[:dims]


def pca_fingerprint(path: str | Path = PCA_PATH) -> str:
    """The PCA file's content hash (in the settings id)."""
    return _load(str(path))[3]


def pca_fitted_on(path: str | Path = PCA_PATH) -> str:
    return _load(str(path))[2]
