"""Crop voting (ranking=voting) against distance ranking, in one run, on the same queries and galleries.

    .venv/bin/python bench/bench_voting.py [--out var/suite-synthetic] [--store <out>/store] [--panoramas 80]
                                           [--queries 60] [--query-panoramas 30] [--k 10]
                                           [--gardens-point ../shared/data/gardens_point] [--gp-queries 200]

Both rankings go through the Python API's own search (VPR.search: vpr.views cuts, vpr.voting votes, the
LocalSearcher over the store), with VPR's default model and multi-scale descriptor in ONNX Runtime (the
embedders' engine). Conditions (R@1 at 25 m; with --k candidates per view for voting, the API's default 10):

- synthetic photos: the validation suite's synthetic-day query photos (bench/suite_synthetic.py: gallery
  suite-synthetic of --panoramas panoramas, seed 23, each cut into 7 crops by the build; --queries photos
  3-15 m from the nearest panorama, fov 60-90) — voting cuts each photo into 3 crops of 60 % width;
- synthetic panoramas: --query-panoramas query panoramas of the same world at the suite's day query
  positions and headings (the same sampler, so 3-15 m from the nearest gallery panorama), rendered 1792×3584
  with only the central 512-row band ray cast (vpr.synthetic.render_panorama band_rows: the band is what
  the 7 crops see; above and below is a flat sky / ground fill) — distance ranking searches the whole 2:1
  image as one, voting its 7 gnomonic crops;
- Gardens Point day_right → night_right (read from shared/, never copied): single photos, where voting over
  3 overlapping crops of each query frame can still be measured; skipped when the data is not there.

Datasets are rendered once and cached under --out (suite_synthetic's markers), so a rerun only searches.

Measured 2026-12-17 at the defaults (424 s from scratch on 2 shared cores):

    condition                 n  views dist R@1      [95% CI] vote R@1      [95% CI] fixed broke      s
    synthetic photos         60      3   0.450  [0.33, 0.58]   0.550  [0.42, 0.67]    13     7     24
    synthetic panoramas      30      7   0.200  [0.07, 0.33]   0.833  [0.70, 0.97]    21     2     30
    GP day_right→night_right  200      3   0.790  [0.73, 0.84]   0.600  [0.53, 0.67]     5    43     95
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from suite_synthetic import CENTRE, QUERY_SETS, RENDERER, SEED, _cached, bootstrap_ci, conditions  # noqa: E402

from vpr.evaluation import first_positive_ranks  # noqa: E402
from vpr.images import decode_image  # noqa: E402

RADIUS_M = 25.0
DEFAULT_GP = Path(__file__).resolve().parents[2] / "shared" / "data" / "gardens_point"


def query_panoramas(root: Path, city_name: str, n_panoramas: int, n_queries: int, seed: int) -> Path:
    """`n_queries` day query panoramas at the day query sampler's positions and headings; returns their CSV."""
    from PIL import Image

    from vpr import synthetic
    from vpr.geo import offset_to_lat_lng

    stem = f"query-panoramas-{n_queries}"
    params = {"seed": seed, "n_panoramas": n_panoramas, "n_queries": n_queries, "band_rows": 512, "renderer": RENDERER}

    def render():
        print(f"rendering {n_queries} query panoramas", flush=True)
        city = synthetic.SyntheticCity(city_name, *CENTRE, seed=seed, style="default")
        (root / stem).mkdir(parents=True, exist_ok=True)
        with open(root / f"{stem}.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["path", "lat", "lng"])
            samples = city.sample_queries(city.pano_positions(n_panoramas), n_queries, QUERY_SETS["day"])
            for k, q in enumerate(samples):
                image = city.render_panorama(q["east"], q["north"], q["heading"], band_rows=512)
                path = f"{stem}/{city_name}_qp{k:04d}.jpg"
                Image.fromarray(image).save(root / path, quality=90)
                lat, lng = offset_to_lat_lng(city.lat, city.lng, q["east"], q["north"])
                writer.writerow([path, f"{float(lat):.7f}", f"{float(lng):.7f}"])

    _cached(root / f"{stem}.json", params, render)
    return root / f"{stem}.csv"


def read_queries(csv_path: Path, limit: int | None = None) -> tuple[list[Path], np.ndarray]:
    with open(csv_path, newline="") as handle:
        rows = list(csv.DictReader(handle))[:limit]
    return [csv_path.parent / r["path"] for r in rows], np.array([[float(r["lat"]), float(r["lng"])] for r in rows])


@dataclasses.dataclass
class Row:
    condition: str
    queries: int
    views: str
    distance: np.ndarray  # 0/1 hit at rank 1 per query
    voting: np.ndarray
    seconds: float

    def line(self) -> str:
        d, v = self.distance, self.voting
        ci = lambda hits: "[{:.2f}, {:.2f}]".format(*bootstrap_ci(hits))  # noqa: E731
        fixed, broke = int(((v == 1) & (d == 0)).sum()), int(((v == 0) & (d == 1)).sum())
        return (
            f"{self.condition:<22} {self.queries:>4} {self.views:>6} {d.mean():>7.3f} {ci(d):>13} {v.mean():>7.3f}"
            f" {ci(v):>13} {fixed:>5} {broke:>5} {self.seconds:>6.0f}"
        )


def measure(api, name: str, city: str, paths: list[Path], truth: np.ndarray, views: str, k: int) -> Row:
    started = time.perf_counter()
    images = [decode_image(str(p)).pixels for p in paths]
    hits = {}
    for ranking in ("distance", "voting"):
        results = api.search(images, k=k, cities=[city], ranking=ranking)
        ranks = first_positive_ranks(truth, [[(p.lat, p.lng) for p in preds] for preds in results], RADIUS_M)
        hits[ranking] = np.array([r == 1 for r in ranks], float)
    row = Row(name, len(paths), views, hits["distance"], hits["voting"], time.perf_counter() - started)
    print(row.line(), flush=True)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("var/suite-synthetic"), help="Datasets (cached).")
    parser.add_argument("--store", type=Path, default=None, help="Gallery store (default: <out>/store).")
    parser.add_argument("--panoramas", type=int, default=80)
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--query-panoramas", type=int, default=30)
    parser.add_argument("--k", type=int, default=10, help="Predictions per query; voting: candidates per view.")
    parser.add_argument("--gardens-point", type=Path, default=DEFAULT_GP)
    parser.add_argument("--gp-queries", type=int, default=200)
    parser.add_argument("--engine", default="onnxruntime", choices=("onnxruntime", "torch"))
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    from vpr.api import VPR

    torch.set_num_threads(1)  # the 2 cores are shared
    started = time.perf_counter()
    [day] = conditions(args.out, args.panoramas, args.queries, SEED, ["synthetic-day"])
    root = day.queries_csv.parent
    panoramas_csv = query_panoramas(root, "suite-synthetic", args.panoramas, args.query_panoramas, SEED)
    print(f"datasets ready in {time.perf_counter() - started:.0f} s", flush=True)
    api = VPR(args.store or args.out / "store", progress=False, engine=args.engine)
    day.build(api)
    print(
        f"\n{'condition':<22} {'n':>4} {'views':>6} {'dist R@1':>7} {'[95% CI]':>13} {'vote R@1':>7} {'[95% CI]':>13}"
        f" {'fixed':>5} {'broke':>5} {'s':>6}"
    )
    rows = [
        measure(api, "synthetic photos", day.city, *read_queries(day.queries_csv), "3", args.k),
        measure(api, "synthetic panoramas", day.city, *read_queries(panoramas_csv), "7", args.k),
    ]
    gp = args.gardens_point
    if (gp / "day_right.csv").exists():
        api.build("gp-day-right", gp / "day_right.csv")
        paths, truth = read_queries(gp / "night_right.csv", args.gp_queries)
        rows.append(measure(api, "GP day_right→night_right", "gp-day-right", paths, truth, "3", args.k))
    else:
        print(f"Gardens Point not found at {gp}: skipped")
    print(
        f"R@1 at {RADIUS_M:g} m; 95 % bootstrap CI over the queries; fixed / broke = queries voting made right / "
        f"wrong; k = {args.k} candidates per view; s = seconds for both rankings"
    )
    elapsed = time.perf_counter() - started
    print(f"{elapsed:.0f} s in all")
    out = args.out / f"bench_voting-{time.strftime('%Y%m%d-%H%M%S')}.json"
    summary = [
        {
            "condition": r.condition,
            "queries": r.queries,
            "views": r.views,
            "distance_R@1": float(r.distance.mean()),
            "voting_R@1": float(r.voting.mean()),
            "seconds": r.seconds,
        }
        for r in rows
    ]
    out.write_text(
        json.dumps(
            {
                "settings": vars(args) | {"out": str(args.out), "store": str(args.store), "gardens_point": str(gp)},
                "rows": summary,
            },
            indent=2,
        )
    )
    print(f"written {out}")


if __name__ == "__main__":
    main()
