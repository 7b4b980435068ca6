"""The compact descriptor (issue 12, item 2): plain PCA against PCA-whitening (and fractions of it: each component
divided by its eigenvalue to the power fraction / 2) of the multi-scale descriptor,
at several dimensions, fitted on the synthetic training cities (vpr.training.synthetic_data, seeds 1000 and
up: never a benchmark's gallery or queries) and measured by global R@1 on the validation suite, beside the
unprojected 1280-d descriptor in the same run.

    .venv/bin/python bench/bench_projection.py [--out var/bench/projection] [--dims 128,256,512] [--whitenings 0,0.5,1]
                                               [--parts gp,gp-degraded,synthetic] [--degradations long128,...]
                                               [--fit-seeds 1000,1001,1002,1003]

Each image is embedded once, before the projection, at each of the descriptor's long sides (cached under
--out); every variant then applies its projection to those rows exactly as the model does (projection,
L2, then the scales' L2-normalised sum), so the variants differ only by the projection. R@1: the nearest
gallery crop within 25 m of the query (Gardens Point: its frame within ±2). Prints one table and writes
it as JSON under --out.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_gardens_point import DEFAULT_DATA  # noqa: E402
from bench_suite import RADIUS_M, query_pixels, read_queries, suite_conditions  # noqa: E402

from vpr.api import VPR  # noqa: E402
from vpr.datasets import read_images  # noqa: E402
from vpr.forward import build_forward  # noqa: E402
from vpr.geo import haversine_m  # noqa: E402
from vpr.images import decode_image, resize_long_side  # noqa: E402
from vpr.models import fit_projection, load_model  # noqa: E402
from vpr.multiscale import DEFAULT_LONG_SIDES, combine_scales  # noqa: E402
from vpr.training.compact import unprojected  # noqa: E402
from vpr.training.synthetic_data import training_cities  # noqa: E402


class Unprojected:
    """Pre-projection descriptors at every long side, (S, D) per image, cached on disk by image and degradation."""

    SAVE_EVERY = 200  # new rows between saves: a run stopped by its time budget keeps what it embedded

    def __init__(self, model, cache: Path):
        self.model, self.path = model, cache
        self.rows: dict[str, np.ndarray] = dict(np.load(cache)) if cache.exists() else {}
        self.unsaved = 0
        self.forward = None  # a model without a projection serves its unprojected rows, faster through ONNX Runtime

    def __call__(self, path: str, degrade: str | None = None) -> np.ndarray:
        key = f"{path}|{degrade or ''}"
        if key not in self.rows:
            pixels = query_pixels(path, degrade) if degrade else decode_image(path).pixels
            self.rows[key] = self.embed(pixels)
            self.unsaved += 1
            if self.unsaved >= self.SAVE_EVERY:
                self.save()
        return self.rows[key]

    def embed(self, pixels: np.ndarray) -> np.ndarray:
        """(S, D): each long side's descriptor before any projection, as vpr.training.compact.unprojected."""
        if self.model.projection is not None:
            return unprojected(self.model, pixels)
        if self.forward is None:
            cache = self.path.parent / "onnx-cache"
            self.forward = build_forward("onnxruntime", self.model, threads=torch.get_num_threads(), cache_dir=cache)
        return np.concatenate([self.forward.run(resize_long_side(pixels, side)[None]) for side in DEFAULT_LONG_SIDES])

    def many(self, paths, degrade=None) -> np.ndarray:
        return np.stack([self(path, degrade) for path in paths])

    def save(self) -> None:
        if not self.unsaved:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        partial = self.path.with_name(self.path.stem + ".partial.npz")  # replaced whole: never half-written
        np.savez(partial, **self.rows)
        partial.replace(self.path)
        self.unsaved = 0
        print(f"{self.path.name}: {len(self.rows)} images embedded and saved", flush=True)  # a long step's progress


def project(rows: np.ndarray, projection) -> np.ndarray:
    """(N, S, D) unprojected rows → (N, d) served descriptors: as VPRModel.aggregate and combine_scales do."""
    if projection is None:
        return combine_scales(rows)
    weight, bias = projection
    count, scales, dim = rows.shape
    # one (N·S, D) product: numpy runs a stacked (N, S, D) @ (D, d) as N small products, 30× slower here
    out = (rows.reshape(count * scales, dim) @ weight.T + bias).reshape(count, scales, -1)
    out /= np.maximum(np.linalg.norm(out, axis=2, keepdims=True), 1e-12)
    return combine_scales(out)


def frames(csv_path: Path) -> np.ndarray:
    with open(csv_path, newline="") as handle:
        return np.array([int(row["frame"]) for row in csv.DictReader(handle)])


def recall_at_1(database: np.ndarray, queries: np.ndarray, right) -> float:
    nearest = np.argmax(queries @ database.T, axis=1)
    return float(np.mean([right(q, int(n)) for q, n in enumerate(nearest)]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("var/bench/projection"))
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--dims", default="128,256,512")
    parser.add_argument("--whitenings", default="0,0.5,1", help="Fractions of a whitening (fit_pca).")
    parser.add_argument("--parts", default="gp,gp-degraded,synthetic")
    parser.add_argument("--degradations", default="long128,blur2,jpeg20,left-cut")
    parser.add_argument("--fit-seeds", default="1000,1001,1002,1003")
    parser.add_argument("--synthetic-queries", type=int, default=60)
    args = parser.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    model = load_model()
    rows = Unprojected(model, args.out / "unprojected.npz")
    api = VPR(store=args.out / "store", progress=False)

    seeds = [int(s) for s in args.fit_seeds.split(",")]
    fit_set = training_cities(args.out / "training", seeds)
    fit_paths = [r.path for r in fit_set.gallery + fit_set.queries]
    print(f"fitting on {len(fit_paths)} images of training cities {seeds} at {DEFAULT_LONG_SIDES}", flush=True)
    learned = rows.many(fit_paths).reshape(-1, model.pre_projection_dim)  # every scale's row is a sample
    rows.save()

    variants: dict[str, tuple | None] = {"unprojected-1280": None}
    for dim in (int(d) for d in args.dims.split(",")):
        for whiten in (float(w) for w in args.whitenings.split(",")):
            layer = fit_projection(model, learned, dim, whiten).projection
            kind = {0: "PCA", 1: "whitened"}.get(whiten, f"{whiten:g}-whitened")
            variants[f"{kind}-{dim}"] = (layer.weight.detach().numpy(), layer.bias.detach().numpy())

    conditions = suite_conditions(
        set(args.parts.split(",")),
        args.data,
        args.out / "synthetic",
        args.synthetic_queries,
        set(args.degradations.split(",")),
    )
    table = []
    for condition in conditions:
        if condition.panoramas:
            gallery = api.crop(condition.database_csv, args.out / "crops" / condition.city, condition.city)
        else:
            gallery = read_images(condition.database_csv)
        queries = read_queries(condition.queries_csv)
        db_rows = rows.many([record.path for record in gallery])
        q_rows = rows.many([path for path, _, _ in queries], condition.degrade)
        rows.save()
        if condition.panoramas:
            lat, lng = np.array([r.lat for r in gallery]), np.array([r.lng for r in gallery])

            def right(q, n, lat=lat, lng=lng, queries=queries):
                return haversine_m(queries[q][1], queries[q][2], lat[n], lng[n]) <= RADIUS_M
        else:  # Gardens Point: the walks are frame-aligned, a frame within ±2 is right
            db_frames, q_frames = frames(condition.database_csv), frames(condition.queries_csv)

            def right(q, n, db_frames=db_frames, q_frames=q_frames):
                return abs(q_frames[q] - db_frames[n]) <= 2

        result = {"condition": condition.name, "queries": len(queries)}
        for name, projection in variants.items():
            result[name] = recall_at_1(project(db_rows, projection), project(q_rows, projection), right)
        table.append(result)
        print(f"{condition.name:<34}" + "".join(f"{name}={result[name]:.3f} " for name in variants), flush=True)

    print(f"\n{'condition':<34}" + "".join(f"{name:>18}" for name in variants))
    for result in table:
        print(f"{result['condition']:<34}" + "".join(f"{result[name]:18.3f}" for name in variants))
    means = {name: float(np.mean([r[name] for r in table])) for name in variants}
    worst = {name: float(min(r[name] - r["unprojected-1280"] for r in table)) for name in variants}
    print(f"{'mean':<34}" + "".join(f"{means[name]:18.3f}" for name in variants))
    print(f"{'worst change vs 1280':<34}" + "".join(f"{worst[name]:+18.3f}" for name in variants))
    report = {
        "fit": {"seeds": seeds, "images": len(fit_paths), "long_sides": list(DEFAULT_LONG_SIDES)},
        "table": table,
        "mean": means,
        "worst_change": worst,
        "seconds": time.monotonic() - started,
        "date": time.strftime("%Y-%m-%d"),
    }
    (args.out / "projection.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out / 'projection.json'} after {report['seconds']:.0f} s")


if __name__ == "__main__":
    main()
