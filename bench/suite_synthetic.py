"""The synthetic part of the validation suite (issue 14, item 2): day, night, viewpoint and repetitive conditions.

    .venv/bin/python bench/suite_synthetic.py [--out var/suite-synthetic] [--store var/suite-synthetic/store]
                                              [--panoramas 80] [--queries 60] [--rerank-k 20] [--only NAME,...]

Two galleries of `--panoramas` panoramas, each cut into crops by the build, and five query sets of `--queries`
photos with ground-truth lat/lng (positives within 25 m):

- synthetic-day: day queries 3-15 m from the nearest panorama, fov 60-90 (the renderer's defaults);
- synthetic-night: night queries of the same gallery, at the same positions and headings as the day ones
  (the query sampler is keyed by the city, not the condition), so day vs night is a paired comparison;
- synthetic-viewpoint: day queries 10-25 m from the nearest panorama with a narrower fov (45-70), same gallery;
- repetitive-day, repetitive-night: the renderer's `style="repetitive"` (vpr.synthetic.REPEAT_SEGMENTS equal
  buildings per block face alternating between two facade modules, the same all over the city), where wrong
  places share many local matches and only large-scale cues (each block's wall paint, piazzas, the sun's side)
  tell places apart: the condition in which spatial verification overrides a right global answer.

The worlds are cities of their own, named suite-synthetic and suite-repetitive, seed 23, around Bologna: the
renderer keys its RNG by name and seed and the demo cities use seeds 0-2, so no demo city is in the suite.
The suite is tuning data itself: it chose the re-ranking overtake rule (bench/bench_suite.py, with Gardens
Point) and, alone, the confidence calibration (bench/calibration_suite.py). Rendering is
deterministic (fixed seed), and datasets are cached under --out: a gallery or query set whose marker file
records the same parameters (and the same renderer source) is not rendered again.

Other benches loop over the suite with

    from suite_synthetic import conditions        # bench/ on sys.path
    for c in conditions(out_dir):                 # renders what is missing
        c.build(api)                              # VPR.build(c.city, panoramas=c.database_csv, pois=c.pois_csv)
        report = c.evaluate(api, rerank=True)     # VPR.evaluate(c.queries_csv, city=c.city, radius_m=c.radius_m)

Run as a script, it measures R@1 (with a bootstrap 95 % interval over the queries) of the served search path,
VPR's default model and multi-scale descriptor in ONNX Runtime (the embedders' engine), global against
re-ranked (top --rerank-k), for every condition, prints one table and writes it as JSON under --out.

Measured 2026-12-16 at the defaults (80 panoramas, 60 queries each; 520 s from scratch on 2 shared cores):

    condition              n    global R@1 [95% CI]    re-rank 20 R@1 [95% CI]  R@20 top1 changed fixed broke
    synthetic-day         60     0.450 [0.33, 0.58]         0.650 [0.53, 0.77] 0.950         0.68    17     5
    synthetic-night       60     0.200 [0.10, 0.30]         0.517 [0.38, 0.65] 0.867         0.88    22     3
    synthetic-viewpoint   60     0.100 [0.03, 0.18]         0.117 [0.05, 0.20] 0.450         0.85     3     2
    repetitive-day        60     0.217 [0.12, 0.33]         0.133 [0.05, 0.22] 0.850         0.85     4     9
    repetitive-night      60     0.133 [0.05, 0.22]         0.083 [0.02, 0.15] 0.767         0.90     3     6

A random panorama lies within 25 m of a query for 0.06 of them (0.02 for viewpoint). With --queries 200 (the
first 60 are the same queries), the repetitive drop holds by day and all but vanishes at night, where the
global ranking is near chance too: repetitive-day 0.205 -> 0.135 (14 fixed, 28 broke), repetitive-night
0.125 -> 0.115 (16, 18), synthetic-day 0.450 -> 0.665 (57, 14).

The repetitive style was shaped by this bench so that it shows re-ranking overriding right global answers:
identical modules without the block tint left both rankings near chance (day 0.100 global, 0.083 re-ranked;
night 0.150, 0.100), and giving each building its own height made re-ranking win (0.133 -> 0.183). Its
figures are therefore a test of that failure, not an unbiased estimate of anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

from vpr import synthetic
from vpr.synthetic import QueryDefaults, SyntheticCity, write_city, write_queries

SEED = 23  # the demo cities use seeds 0-2: no demo city is in the suite
CENTRE = (44.4949, 11.3426)  # Bologna, which is no demo city
RADIUS_M = 25.0
# The renderer's source in the cache markers: a changed renderer renders the datasets again.
RENDERER = hashlib.sha256(Path(synthetic.__file__).read_bytes()).hexdigest()[:16]
GALLERIES = {"suite-synthetic": "default", "suite-repetitive": "repetitive"}  # gallery (= world name) -> style
QUERY_SETS = {
    "day": QueryDefaults(night_fraction=0.0),
    "night": QueryDefaults(night_fraction=1.0),
    "viewpoint": QueryDefaults(
        min_offset_m=10.0, max_offset_m=25.0, min_fov_deg=45.0, max_fov_deg=70.0, night_fraction=0.0
    ),
}
CONDITIONS = [  # name, gallery, query set
    ("synthetic-day", "suite-synthetic", "day"),
    ("synthetic-night", "suite-synthetic", "night"),
    ("synthetic-viewpoint", "suite-synthetic", "viewpoint"),
    ("repetitive-day", "suite-repetitive", "day"),
    ("repetitive-night", "suite-repetitive", "night"),
]


@dataclasses.dataclass(frozen=True)
class Condition:
    """One condition of the suite: a gallery of panoramas (metadata CSV) and a query CSV with ground truth."""

    name: str
    city: str  # the gallery to build and search: the world's name and a digest of what was rendered
    database_csv: Path  # panorama metadata: build it with panoramas=, so it is cut into crops
    queries_csv: Path  # path,lat,lng,... manifest
    pois_csv: Path
    radius_m: float = RADIUS_M

    def build(self, api):
        return api.build(self.city, panoramas=self.database_csv, pois=self.pois_csv)

    def evaluate(self, api, **kwargs) -> dict:
        kwargs.setdefault("k", 20)
        return api.evaluate(self.queries_csv, city=self.city, radius_m=self.radius_m, **kwargs)


def _cached(marker: Path, params: dict, make) -> None:
    """Run make() unless marker records the same params; the marker is written last, so a killed render
    is redone."""
    if marker.exists() and json.loads(marker.read_text()) == params:
        return
    make()
    marker.write_text(json.dumps(params, indent=1, sort_keys=True))


def conditions(
    out_dir: str | Path,
    n_panoramas: int = 80,
    n_queries: int = 60,
    seed: int = SEED,
    names: list[str] | None = None,
    log=print,
) -> list[Condition]:
    """The suite's synthetic conditions (all, or those in names), rendering under out_dir what is missing."""
    out_dir = Path(out_dir)
    wanted = [c for c in CONDITIONS if names is None or c[0] in names]
    if names is not None and len(wanted) != len(names):
        raise ValueError(f"unknown condition in {names}; known: {', '.join(c[0] for c in CONDITIONS)}")
    result = []
    for name, gallery, query_set in wanted:
        style = GALLERIES[gallery]
        root = out_dir / f"{gallery}-seed{seed}-{n_panoramas}p"
        root.mkdir(parents=True, exist_ok=True)
        params = {
            "style": style,
            "seed": seed,
            "n_panoramas": n_panoramas,
            "centre": list(CENTRE),
            "renderer": RENDERER,
        }

        def gallery_files(gallery=gallery, root=root, style=style):
            log(f"rendering {gallery} ({style}, seed {seed}): {n_panoramas} panoramas")
            write_city(gallery, root, n_panoramas=n_panoramas, n_queries=0, seed=seed, center=CENTRE, style=style)

        _cached(root / "gallery.json", params, gallery_files)
        stem = f"queries-{query_set}-{n_queries}"
        defaults = QUERY_SETS[query_set]

        def query_files(gallery=gallery, root=root, style=style, stem=stem, defaults=defaults):
            log(f"rendering {gallery} {stem}")
            city = SyntheticCity(gallery, *CENTRE, seed=seed, style=style)
            write_queries(city, root, city.pano_positions(n_panoramas), n_queries, defaults, stem=stem)

        _cached(
            root / f"{stem}.json",
            {**params, "n_queries": n_queries, "query_defaults": dataclasses.asdict(defaults)},
            query_files,
        )
        # The store keys items by pano_id, not by pixels: a gallery rendered anew (another renderer, seed or size)
        # must be another city, or a store that built the old one would keep serving its descriptors.
        city = f"{gallery}-{hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:8]}"
        result.append(Condition(name, city, root / "panoramas.csv", root / f"{stem}.csv", root / "pois.csv"))
    return result


def bootstrap_ci(hits: np.ndarray, resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95 % percentile interval of the mean of 0/1 hits, resampling queries."""
    rng = np.random.default_rng(seed)
    means = hits[rng.integers(0, len(hits), (resamples, len(hits)))].mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def summarise(condition: Condition, global_report: dict, rerank_report: dict) -> dict:
    g = np.array([q["first_positive_rank"] == 1 for q in global_report["per_query"]], float)
    r = np.array([q["first_positive_rank"] == 1 for q in rerank_report["per_query"]], float)
    changed = np.mean([a["top1"] != b["top1"] for a, b in zip(global_report["per_query"], rerank_report["per_query"])])
    return {
        "condition": condition.name,
        "queries": len(g),
        "global_R@1": float(g.mean()),
        "global_R@1_ci95": bootstrap_ci(g),
        "rerank_R@1": float(r.mean()),
        "rerank_R@1_ci95": bootstrap_ci(r),
        "global_R@20": global_report["recall"]["R@20"],
        "top1_changed": float(changed),
        "rerank_fixed": int(((r == 1) & (g == 0)).sum()),  # queries re-ranking made right
        "rerank_broke": int(((r == 0) & (g == 1)).sum()),  # queries re-ranking made wrong
        "unverified_queries": rerank_report["unverified_queries"],
    }


def print_table(rows: list[dict], rerank_k: int) -> None:
    print(
        f"\n{'condition':<20} {'n':>3} {'global R@1 [95% CI]':>22} {f're-rank {rerank_k} R@1 [95% CI]':>26}"
        f" {'R@20':>5} {'top1 changed':>12} {'fixed':>5} {'broke':>5}"
    )
    for r in rows:
        g = f"{r['global_R@1']:.3f} [{r['global_R@1_ci95'][0]:.2f}, {r['global_R@1_ci95'][1]:.2f}]"
        rr = f"{r['rerank_R@1']:.3f} [{r['rerank_R@1_ci95'][0]:.2f}, {r['rerank_R@1_ci95'][1]:.2f}]"
        print(
            f"{r['condition']:<20} {r['queries']:>3} {g:>22} {rr:>26} {r['global_R@20']:>5.3f}"
            f" {r['top1_changed']:>12.2f} {r['rerank_fixed']:>5} {r['rerank_broke']:>5}"
        )
    print(
        "R@1 at 25 m; R@20 = the global ranking's, the ceiling for re-ranking; top1 changed = share of queries whose "
        "first answer re-ranking changed; fixed / broke = queries it made right / wrong"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("var/suite-synthetic"), help="Datasets and reports.")
    parser.add_argument("--store", type=Path, default=None, help="Gallery store (default: <out>/store).")
    parser.add_argument("--panoramas", type=int, default=80)
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--rerank-k", type=int, default=20)
    parser.add_argument("--engine", default="onnxruntime", choices=("onnxruntime", "torch"))
    parser.add_argument("--only", default=None, help="Comma-separated condition names (default all).")
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    from vpr.api import VPR

    torch.set_num_threads(1)  # the 2 cores are shared
    started = time.perf_counter()
    suite = conditions(args.out, args.panoramas, args.queries, args.seed, args.only.split(",") if args.only else None)
    print(f"datasets ready in {time.perf_counter() - started:.0f} s")
    api = VPR(args.store or args.out / "store", progress=False, engine=args.engine)  # default model, 320+512
    rows = []
    for c in suite:
        t = time.perf_counter()
        c.build(api)
        api.prepare_rerank(c.city)  # the gallery's local features, cached in the store
        global_report = c.evaluate(api, rerank=False)
        rerank_report = c.evaluate(api, rerank=True, rerank_k=args.rerank_k)
        rows.append(summarise(c, global_report, rerank_report))
        rows[-1]["model_id"] = global_report["model_id"]
        print(
            f"{c.name}: global R@1 {rows[-1]['global_R@1']:.3f}, re-ranked {rows[-1]['rerank_R@1']:.3f} "
            f"({time.perf_counter() - t:.0f} s)",
            flush=True,
        )
    print_table(rows, args.rerank_k)
    elapsed = time.perf_counter() - started
    print(f"{elapsed:.0f} s in all")
    out = args.out / f"suite_synthetic-{time.strftime('%Y%m%d-%H%M%S')}.json"
    settings = {"panoramas": args.panoramas, "queries": args.queries, "seed": args.seed, "rerank_k": args.rerank_k}
    out.write_text(json.dumps({"settings": settings, "seconds": elapsed, "rows": rows}, indent=2))
    print(f"written {out}")


if __name__ == "__main__":
    main()
