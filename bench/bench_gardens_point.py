"""Gardens Point Walking through the product's own search path: R@1/5/10/20 at 25 m per pair.

    .venv/bin/python bench/bench_gardens_point.py [--data ../shared/data/gardens_point] [--out var/bench]

Builds each database as a gallery in a temporary store, searches the queries, prints a
table and writes JSON. The data is read from shared/, never copied into the project.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from vpr.api import VPR

PAIRS = [("day_right", "night_right"), ("day_left", "day_right"), ("day_left", "night_right")]
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gardens_point"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, default=Path("var/bench"))
    parser.add_argument("--model", default=None)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as store:
        api = VPR(store, model=args.model, progress=False)
        for database, queries in PAIRS:
            city = database.replace("_", "-")
            api.build(city, args.data / f"{database}.csv")
            started = time.perf_counter()
            report = api.evaluate(args.data / f"{queries}.csv", city=city, radius_m=25.0)
            per_query_ms = (time.perf_counter() - started) / report["count"] * 1000
            rows.append({"pair": f"{database} → {queries}", **report["recall"], "ms_per_query": round(per_query_ms, 1),
                         "model_id": report["model_id"]})
    print(f"{'database → queries':<28} {'R@1':>6} {'R@5':>6} {'R@10':>6} {'R@20':>6} {'ms/query':>9}")
    for row in rows:
        print(f"{row['pair']:<28} {row['R@1']:>6.3f} {row['R@5']:>6.3f} {row['R@10']:>6.3f} {row['R@20']:>6.3f}"
              f" {row['ms_per_query']:>9.1f}")
    print(f"model {rows[0]['model_id']}; positives within 25 m (±2 frames)")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gardens_point.json").write_text(json.dumps(rows, indent=2, ensure_ascii=False))


if __name__ == "__main__":
    main()
