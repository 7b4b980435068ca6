"""How real the scale benchmarks' distractors look (issue 12, item 5): real descriptors beside the same number
of rows from bench/distractors.py's generator, on two measures, side by side:

- the distribution of each row's nearest-neighbour distance within its own set;
- the 10-recall@10 of one fixed IVF-PQ index built on each set (200 of its rows held out as queries).

A generator whose rows are easier for the index than real data (higher recall, larger gaps) does not count.

    .venv/bin/python bench/bench_distractors.py [--out var/bench/distractors] [--rank 128]
                                                [--cache var/bench/projection]

The real descriptors are the served 1280-d multi-scale descriptor of: the synthetic training cities
1000-1003 rendered as galleries are (which fit the generator: distractors.fitted_generator), the
validation suite's synthetic gallery crops, and the Gardens Point frames; the generated rows are drawn
before the projection, every scale apart, and combined as served; embedded through bench/bench_projection.py's cache (run there first, or pass --cache to a
folder where they are embedded on the way).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_gardens_point import DEFAULT_DATA  # noqa: E402
from bench_projection import Unprojected, project  # noqa: E402
from distractors import FIT_PANO_HEIGHT, FIT_SEEDS, fitted_generator  # noqa: E402
from suite_synthetic import conditions  # noqa: E402

from vpr.api import VPR  # noqa: E402
from vpr.datasets import read_images  # noqa: E402
from vpr.models import load_model  # noqa: E402

QUERIES = 200
PERCENTILES = (5, 25, 50, 75, 95)


def nearest_distances(rows: np.ndarray) -> np.ndarray:
    """Each row's squared L2 distance to its nearest other row."""
    index = faiss.IndexFlatL2(rows.shape[1])
    index.add(rows)
    distances, _ = index.search(rows, 2)
    return distances[:, 1]


def ivfpq_recall(rows: np.ndarray, seed: int = 0) -> float:
    """10-recall@10 of one fixed IVF-PQ (8 lists, 64 sub-quantisers of 4 bits, nprobe 2: sized for the
    thousand-odd real rows there are) against exact search, over QUERIES rows held out of the set."""
    order = np.random.default_rng(seed).permutation(len(rows))
    queries, base = rows[order[:QUERIES]], rows[order[QUERIES:]]
    exact = faiss.IndexFlatL2(rows.shape[1])
    exact.add(base)
    _, truth = exact.search(queries, 10)
    index = faiss.IndexIVFPQ(faiss.IndexFlatL2(rows.shape[1]), rows.shape[1], 8, 64, 4)
    index.train(base)
    index.add(base)
    index.nprobe = 2
    _, found = index.search(queries, 10)
    return float(np.mean([len(set(t) & set(f)) / 10 for t, f in zip(truth, found)]))


def describe(rows: np.ndarray) -> dict:
    nearest = nearest_distances(rows)
    return {
        "rows": len(rows),
        "nn_distance_percentiles": {str(p): float(np.percentile(nearest, p)) for p in PERCENTILES},
        "ivfpq_10_recall_at_10": ivfpq_recall(rows),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("var/bench/distractors"))
    parser.add_argument("--cache", type=Path, default=Path("var/bench/projection"))
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--rank", type=int, default=128)
    args = parser.parse_args()
    started = time.monotonic()
    args.out.mkdir(parents=True, exist_ok=True)
    model = load_model()
    rows = Unprojected(model, args.cache / "unprojected.npz")
    api = VPR(store=args.cache / "store", progress=False)
    generator, fit_crops = fitted_generator(rows, args.cache, args.rank)
    fit_gallery = project(fit_crops, None)
    suite = conditions(args.cache / "synthetic", n_queries=60, log=lambda *_: None)
    crops = []
    for condition in {c.city: c for c in suite}.values():
        crops += api.crop(condition.database_csv, args.cache / "crops" / condition.city, condition.city)
    suite_rows = project(rows.many([r.path for r in crops]), None)
    walks = ("day_left", "day_right", "night_right")
    gp_rows = project(rows.many([r.path for walk in walks for r in read_images(args.data / f"{walk}.csv")]), None)
    real_sets = {
        "training-city crops (the fit)": fit_gallery,
        "suite gallery crops": suite_rows,
        "suite crops + Gardens Point": np.concatenate([suite_rows, gp_rows]),
    }
    rows.save()
    print(
        f"generator: rank {args.rank} over {generator.parts} scales × {generator.dim // generator.parts}-d, fitted on"
        f" the training cities {', '.join(map(str, FIT_SEEDS))} ({FIT_PANO_HEIGHT}-row panoramas); residual σ "
        f"{generator.residual_sigma:.5f}; streets fitted to {len(fit_gallery)} of their crops: median ρ "
        f"{generator.rho:.3f}, spread {generator.spread}"
    )
    header = "".join(f"{'nn d p' + str(p):>10}" for p in PERCENTILES) + f"{'IVF-PQ 10-R@10':>16}"
    print(f"{'set':<40}{'rows':>6}{header}")
    report = {
        "rank": args.rank,
        "fit_crops": len(fit_gallery),
        "rho": generator.rho,
        "spread": generator.spread,
        "sets": {},
    }
    for name, real in real_sets.items():
        generated = project(generator.chunk(0, len(real)).reshape(len(real), generator.parts, -1), None)
        for label, data in ((f"{name}, real", real), (f"{name}, generated", generated)):
            described = describe(np.ascontiguousarray(data, np.float32))
            report["sets"][label] = described
            cells = "".join(f"{v:10.3f}" for v in described["nn_distance_percentiles"].values())
            print(f"{label:<40}{described['rows']:>6}{cells}{described['ivfpq_10_recall_at_10']:16.3f}")
    report["seconds"] = time.monotonic() - started
    report["date"] = time.strftime("%Y-%m-%d")
    (args.out / "distractors.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out / 'distractors.json'} after {report['seconds']:.0f} s")


if __name__ == "__main__":
    main()
