"""The compact descriptor for country-scale galleries: the served model with a PCA projection, fitted once on
the synthetic training cities (vpr.training.synthetic_data: never a benchmark's or a demo's images) and kept
in a checkpoint, so the projection is part of the model id and a cluster runs one descriptor space.

`bench/bench_projection.py` chose COMPACT_DIM against 256 and 512 dimensions: the smallest whose mean R@1 over
the suite's 15 Gardens Point conditions (real photos the fit never saw) stayed within 0.01 of the unprojected
descriptor (the README has the table and says why 256 did not). Of the fractions of a whitening that keep that
mean (vpr.models.projection.fit_pca), COMPACT_WHITEN gave an IVF-PQ city the best recall among distractors
(`bench/bench_quantiser.py`): a full whitening spreads the variance evenly over all dimensions, so the codes'
error drowns the gaps between neighbours, and plain PCA lost the Gardens Point mean.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from vpr.images import decode_image, resize_long_side
from vpr.models.model import VPRModel, fit_projection
from vpr.multiscale import DEFAULT_LONG_SIDES
from vpr.training.provenance import code_commit
from vpr.training.synthetic_data import training_cities

COMPACT_DIM = 768
COMPACT_WHITEN = 0.25
COMPACT_SEEDS = (1000, 1001, 1002, 1003)


@torch.inference_mode()
def unprojected(model: VPRModel, pixels: np.ndarray, long_sides: Sequence[int] = DEFAULT_LONG_SIDES) -> np.ndarray:
    """(S, D) descriptors of one image before the model's projection, one row per long side: what
    fit_projection learns from, and, projected, L2-normalised and combined, the served descriptor."""
    rows = []
    for side in long_sides:
        x = torch.from_numpy(np.array(resize_long_side(pixels, side)[None])).permute(0, 3, 1, 2)
        rows.append(model.forward_unprojected(model.preprocess(x)).numpy()[0])
    return np.stack(rows)


def projection_fitted_on(
    model: VPRModel,
    paths: Sequence[str],
    dim: int,
    whiten: float,
    long_sides: Sequence[int],
    progress: Callable[[int], None] | None = None,
) -> VPRModel:
    """`model` with a new projection to `dim`, fitted on every scale's pre-projection descriptor of `paths`."""
    rows = []
    for path in paths:
        rows.append(unprojected(model, decode_image(path).pixels, long_sides))
        if progress is not None:
            progress(1)
    return fit_projection(model, np.concatenate(rows), dim, whiten)


def fit_compact(
    model: VPRModel,
    data_dir: str | Path,
    *,
    dim: int = COMPACT_DIM,
    whiten: float = COMPACT_WHITEN,
    seeds: Sequence[int] = COMPACT_SEEDS,
    long_sides: Sequence[int] = DEFAULT_LONG_SIDES,
    progress: Callable[[int], None] | None = None,
    **city_options,
) -> tuple[VPRModel, dict]:
    """`model` with a PCA projection to `dim` and `whiten` of a whitening (vpr.models.projection.fit_pca),
    fitted on every scale's descriptor of the crops and queries of the training cities `seeds` (rendered under
    `data_dir` once); and the provenance to record in its checkpoint. `city_options` go to training_city (tests render small cities)."""
    data = training_cities(data_dir, seeds, **city_options)
    paths = [record.path for record in data.gallery + data.queries]
    compact = projection_fitted_on(model, paths, dim, whiten, long_sides, progress)
    provenance = {
        "projection": {"dim": dim, "whiten": whiten, "fitted_on": data.name, "images": len(paths)},
        "seeds": list(seeds),
        "long_sides": list(long_sides),
        "base_model_id": model.model_id,
        "commit": code_commit(),
    }
    return compact, provenance
