"""Fit the PCA of the re-ranking local descriptors shipped as vpr/rerank/local_pca.npz.

    PYTHONPATH=. .venv/bin/python scripts/fit_local_pca.py [--out var/local-pca] [--seed 1000]

Fit data: one synthetic training city (vpr.training.synthetic_data.training_city: its own seed, >= 1000,
never a benchmark's gallery or queries, never a demo city), 40 panoramas cut into the gallery's 512 px
crops and its 120 day/night query photos. Every cell of their block-10 maps at 512 and 320 px, as the served
settings make them (minus the image's mean cell, L2-normalised), is one sample. Writes the mean and the
first 64 principal components (float32) and names the fit data in the file.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from vpr.api import VPR
from vpr.images import decode_image
from vpr.rerank.extractor import LocalFeatureExtractor
from vpr.rerank.projection import PCA_PATH
from vpr.rerank.settings import MULTI_SCALE_SETTINGS
from vpr.training.synthetic_data import training_city

COMPONENTS = 64


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("var/local-pca"))
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--panoramas", type=int, default=40)
    parser.add_argument("--queries", type=int, default=120)
    parser.add_argument("--write", type=Path, default=PCA_PATH)
    args = parser.parse_args()
    torch.set_num_threads(1)
    t0 = time.time()
    city = training_city(args.out, args.seed, panoramas=args.panoramas, queries=args.queries)
    paths = [r.path for r in city.gallery] + [r.path for r in city.queries]
    settings = dataclasses.replace(MULTI_SCALE_SETTINGS, storage="float16", projection=None, max_keypoints=None)
    extractor = LocalFeatureExtractor(VPR(args.out / "store", progress=False).embedder, settings)
    cells = []
    for path in paths:
        f = extractor.extract([decode_image(path).pixels])[0]
        cells += [f.descriptors.astype(np.float32)] + [lv.descriptors.astype(np.float32) for lv in f.levels]
    x = np.concatenate(cells)
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    variance = s**2 / (s**2).sum()
    fitted_on = (
        f"vpr.training.synthetic_data.training_city seed {args.seed} ({args.panoramas} panoramas cut into "
        f"{len(city.gallery)} crops, {len(city.queries)} day/night queries): {len(x)} cells of block "
        f"{settings.block} at {settings.long_side} and {', '.join(map(str, settings.extra_scales))} px, "
        f"transform {settings.transform}"
    )
    np.savez(
        args.write,
        mean=mean.astype(np.float32),
        components=vt[:COMPONENTS].astype(np.float32),
        explained=variance[:COMPONENTS].astype(np.float32),
        fitted_on=np.array(fitted_on),
    )
    for k in (16, 24, 32, 48, 64):
        print(f"first {k} components: {variance[:k].sum():.3f} of the variance")
    print(f"{fitted_on}\nwrote {args.write} in {time.time() - t0:.0f}s")


if __name__ == "__main__":
    main()
