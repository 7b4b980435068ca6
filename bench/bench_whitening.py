"""Lever check: PCA / PCA-whitening of the multi-scale descriptor, learned on the synthetic demo city's
crops (never on Gardens Point), stored in the model (vpr.models.fit_projection); global R@1 at ±2 frames
on the three Gardens Point pairs, against the unprojected multi-scale descriptor.

    make demo            # once: builds the synthetic galleries into var/gallery
    .venv/bin/python bench/bench_whitening.py [--learn-store var/gallery] [--dims 256,512,1024]

Measured 2026-12-13 (2 cores): it hurts both night pairs (whitened-512: 0.680 / 0.435 against 0.790 /
0.565) and moves day_left → day_right by ±0.02, so the product does not whiten: the synthetic city's
statistics do not transfer to real photos, and whitening on any Gardens Point walk would train on the
benchmark.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import torch

from vpr.demo import demo_cities
from vpr.embedding import Embedder
from vpr.gallery.store import GalleryStore
from vpr.images import decode_image, resize_long_side
from vpr.models import fit_projection, load_model
from vpr.multiscale import DEFAULT_LONG_SIDES

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gardens_point"
PAIRS = [("day_right", "night_right"), ("day_left", "night_right"), ("day_left", "day_right")]


@torch.inference_mode()
def unprojected(model, path: str) -> list[np.ndarray]:
    """Pre-projection descriptors of one image at each of the multi-scale descriptor's long sides."""
    pixels = decode_image(path).pixels
    out = []
    for side in DEFAULT_LONG_SIDES:
        x = torch.from_numpy(np.array(resize_long_side(pixels, side)[None])).permute(0, 3, 1, 2)
        out.append(model.forward_unprojected(model.preprocess(x)).numpy()[0])
    return out


def recall_at_1(embedder, walks: dict) -> list[float]:
    descriptors = {name: embedder.embed_files(paths) for name, (paths, _) in walks.items()}
    out = []
    for db, q in PAIRS:
        nearest = np.argmax(descriptors[q] @ descriptors[db].T, 1)
        out.append(float(np.mean(np.abs(walks[db][1][nearest] - walks[q][1]) <= 2)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--learn-store", type=Path, default=Path("var/gallery"), help="the demo's gallery store")
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--dims", default="256,512,1024")
    parser.add_argument("--every", type=int, default=2, help="learn on every n-th synthetic crop")
    args = parser.parse_args()
    torch.set_num_threads(2)
    model = load_model()
    store = GalleryStore(args.learn_store)
    # only the synthetic demo cities: the store may also hold benchmark galleries (e.g. `vpr eval --database`)
    cities = [city for city in demo_cities() if city in store.cities()]
    if not cities:
        raise SystemExit(f"no demo galleries in {args.learn_store}: run `make demo` once first")
    paths = [path for city in cities for path in store.open(city).items.column("path").to_pylist()][:: args.every]
    print(f"learning on {len(paths)} synthetic crops of {', '.join(cities)} at {DEFAULT_LONG_SIDES}", flush=True)
    learned = np.stack([d for path in paths for d in unprojected(model, path)])
    walks = {}
    for name in ("day_left", "day_right", "night_right"):
        with open(args.data / f"{name}.csv", newline="") as handle:
            rows = list(csv.DictReader(handle))
        walks[name] = ([str(args.data / r["path"]) for r in rows], np.array([int(r["frame"]) for r in rows]))
    print(f"{'descriptor':<24}" + "".join(f"{db} → {q}".rjust(28) for db, q in PAIRS))
    rows = [("multi-scale, unprojected", Embedder(model, DEFAULT_LONG_SIDES))]
    for dim in (int(x) for x in args.dims.split(",")):
        for whiten in (False, True):
            rows.append(
                (
                    f"{'whitened' if whiten else 'PCA'}-{dim}",
                    Embedder(fit_projection(model, learned, dim, whiten), DEFAULT_LONG_SIDES),
                )
            )
    for label, embedder in rows:
        print(f"{label:<24}" + "".join(f"{r:28.3f}" for r in recall_at_1(embedder, walks)), flush=True)


if __name__ == "__main__":
    main()
