"""Small query frames: what the input policy (every image resized to the descriptor's long sides, tiny
frames upscaled) does, against the alternatives, on Gardens Point queries shrunk in code.

    .venv/bin/python bench/bench_small_frames.py [--data ../shared/data/gardens_point] [--sides 64,96,128,160]

The galleries are the full-size databases, embedded as served (multi-scale 320+512). Each query is shrunk
to a long side of 64-160 px (box filter), then embedded under each policy:
- served: resized to 320 and 512 (bilinear), the descriptors averaged (today's policy);
- single-320: only the 320 pass (upscaled once, less);
- bicubic, lanczos: as served, but upscaled with a bicubic or Lanczos filter;
- native: no upscaling (passes above the frame's own long side run at its own size).
Prints global R@1 at 25 m (±2 frames) per pair and size, and the mean per policy.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_gardens_point import DEFAULT_DATA, PAIRS  # noqa: E402
from bench_suite import read_queries, resize_long  # noqa: E402

from vpr.api import VPR  # noqa: E402
from vpr.geo import haversine_m  # noqa: E402
from vpr.images import decode_image  # noqa: E402
from vpr.multiscale import combine_scales  # noqa: E402


def resized(image: np.ndarray, side: int, resample) -> np.ndarray:
    return np.asarray(resize_long(Image.fromarray(image), side, resample))


def embed(embedder, image: np.ndarray, policy: str) -> np.ndarray:
    long_side = max(image.shape[:2])
    if policy == "single-320":
        sides = [320]
    elif policy == "native":
        sides = sorted({min(side, long_side) for side in embedder.long_sides})
    else:
        sides = list(embedder.long_sides)
    resample = {"bicubic": Image.Resampling.BICUBIC, "lanczos": Image.Resampling.LANCZOS}.get(
        policy, Image.Resampling.BILINEAR
    )
    per_scale = [embedder.forward(resized(image, side, resample)[None])[0][0] for side in sides]
    return combine_scales(np.stack(per_scale)[None])[0]


POLICIES = ("served", "single-320", "bicubic", "lanczos", "native")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--store", type=Path, default=Path("var/bench/suite_store"))
    parser.add_argument("--sides", default="64,96,128,160")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    api = VPR(args.store, progress=False, engine="onnxruntime")
    embedder = api.embedder
    sides = [int(s) for s in args.sides.split(",")]
    results: dict[str, list[float]] = {p: [] for p in POLICIES}
    print(f"{'pair':<26} {'side':>5} " + " ".join(f"{p:>10}" for p in POLICIES))
    for db, q in PAIRS:
        city = db.replace("_", "-")
        api.build(city, args.data / f"{db}.csv")
        gallery = api.store.open(city)
        queries = read_queries(args.data / f"{q}.csv")
        full = [decode_image(path).pixels for path, _, _ in queries]
        truth = np.array([(lat, lng) for _, lat, lng in queries])
        for side in sides:
            small = [np.asarray(resize_long(Image.fromarray(im), side)) for im in full]
            row = []
            for policy in POLICIES:
                descriptors = np.stack([embed(embedder, im, policy) for im in small]).astype(np.float32)
                found = gallery.search(descriptors, 1, embedder.model_id)
                top = gallery.items.items_at([r[0][1] for r in found])
                ll = np.array([(i["lat"], i["lng"]) for i in top])
                r1 = float((haversine_m(truth[:, 0], truth[:, 1], ll[:, 0], ll[:, 1]) <= 25.0).mean())
                results[policy].append(r1)
                row.append(r1)
            print(f"{db + ' → ' + q:<26} {side:>5} " + " ".join(f"{x:10.3f}" for x in row), flush=True)
    print(f"{'mean':<32} " + " ".join(f"{np.mean(results[p]):10.3f}" for p in POLICIES))


if __name__ == "__main__":
    main()
