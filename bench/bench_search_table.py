"""IVF-PQ search with and without faiss's precomputed search table, per preset, on one thread.

    .venv/bin/python bench/bench_search_table.py [--items 1000000] [--dims 256,768] [--queries 32]

A hot swap serves the new version without the table for the moment it moves over from the old
(vpr.gallery.store.move_search_table); this measures what a search costs then, and whether the table
pays at all in a space. For each --dims it publishes --items of bench_store's synthetic unit rows
into a temporary store as IVF-PQ (built on every core), opens the version with its table (the
baseline) and without, and times GalleryVersion.search per preset: --queries one at a time and
--queries in batches of 16, each way twice, interleaved. Prints a table of ratios (without / with),
checks both give the same hits, writes var/bench/search_table/bench_search_table.json and a PNG.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import faiss
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_store import CITY, MODEL_ID, chunks, unit_rows  # noqa: E402
from vpr.gallery.index import NPROBE_BY_PRECISION, search_table_bytes  # noqa: E402
from vpr.gallery.store import GalleryStore  # noqa: E402

OUT = ROOT / "var" / "bench" / "search_table"
BATCH = 16


def ms_per_query(version, queries: np.ndarray, preset: int, batch: int) -> float:
    started = time.perf_counter()
    for start in range(0, len(queries), batch):
        version.search(queries[start : start + batch], 10, MODEL_ID, precision=preset)
    return (time.perf_counter() - started) / len(queries) * 1e3


def measure(items: int, dim: int, count: int) -> dict:
    folder = Path(tempfile.mkdtemp(prefix="bench-search-table-"))
    try:
        store = GalleryStore(folder)
        faiss.omp_set_num_threads(os.cpu_count() or 1)  # a build uses every core, as `vpr gallery build` does
        started = time.perf_counter()
        store.publish(CITY, *chunks(0, items, dim, seed=1), MODEL_ID, "ivf-pq")
        build_s = time.perf_counter() - started
        faiss.omp_set_num_threads(1)
        queries = unit_rows(np.random.default_rng(9), count, dim)
        with_table, without = store.open(CITY), store.open(CITY, search_table=False)
        for version in (with_table, without):  # the page cache, both ways
            version.search(queries[:BATCH], 10, MODEL_ID, precision=len(NPROBE_BY_PRECISION) - 1)
        rows = []
        for preset in range(len(NPROBE_BY_PRECISION)):
            times = {(way, batch): [] for way in ("with", "without") for batch in (1, BATCH)}
            for _ in range(2):
                for way, version in (("with", with_table), ("without", without)):
                    for batch in (1, BATCH):
                        times[way, batch].append(ms_per_query(version, queries, preset, batch))
            same = with_table.search(queries, 10, MODEL_ID, precision=preset) == without.search(
                queries, 10, MODEL_ID, precision=preset
            )
            rows.append(
                {
                    "preset": preset,
                    "nprobe": NPROBE_BY_PRECISION[preset],
                    **{f"ms_{way}_table_batch{batch}": float(np.mean(t)) for (way, batch), t in times.items()},
                    "same_hits": same,
                }
            )
        return {
            "items": items,
            "dim": dim,
            "build_s": build_s,
            "table_bytes_per_crop": search_table_bytes(with_table.index) / items,
            "rows": rows,
        }
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def plot(report: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    for space in report:
        for batch, style in ((1, "-o"), (BATCH, "--s")):
            ratios = [r[f"ms_without_table_batch{batch}"] / r[f"ms_with_table_batch{batch}"] for r in space["rows"]]
            axis.plot([r["preset"] for r in space["rows"]], ratios, style, label=f"{space['dim']}-d, batch {batch}")
    axis.axhline(1, color="grey", linewidth=0.8)
    axis.set(xlabel="preset", ylabel="ms without the table / with it", title=f"IVF-PQ, {report[0]['items']:,} crops")
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--items", type=int, default=1_000_000)
    parser.add_argument("--dims", default="256,768")
    parser.add_argument("--queries", type=int, default=32)
    args = parser.parse_args()
    report = []
    for dim in (int(d) for d in args.dims.split(",")):
        print(f"{dim}-d: publishing {args.items:,} rows as IVF-PQ", flush=True)
        space = measure(args.items, dim, args.queries)
        report.append(space)
        print(
            f"\n{args.items:,} crops × {dim}-d, IVF-PQ (built in {space['build_s']:.0f} s), search table "
            f"{space['table_bytes_per_crop']:.1f} B/crop; one thread, ms per query, baseline: with the table\n"
        )
        print(f"{'preset':>6}{'nprobe':>8}{'batch 1 with':>14}{'without':>10}{'ratio':>8}", end="")
        print(f"{'batch 16 with':>15}{'without':>10}{'ratio':>8}{'same hits':>11}")
        for r in space["rows"]:
            one = r["ms_without_table_batch1"] / r["ms_with_table_batch1"]
            many = r[f"ms_without_table_batch{BATCH}"] / r[f"ms_with_table_batch{BATCH}"]
            print(
                f"{r['preset']:>6}{r['nprobe']:>8}{r['ms_with_table_batch1']:>14.2f}{r['ms_without_table_batch1']:>10.2f}"
                f"{one:>8.2f}{r[f'ms_with_table_batch{BATCH}']:>15.2f}{r[f'ms_without_table_batch{BATCH}']:>10.2f}"
                f"{many:>8.2f}{str(r['same_hits']):>11}",
                flush=True,
            )
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "bench_search_table.json").write_text(
        json.dumps({"benchmark": "search_table", "settings": vars(args), "spaces": report}, indent=1)
    )
    plot(report, OUT / "bench_search_table.png")
    print(f"wrote {(OUT / 'bench_search_table.json').relative_to(ROOT)} and the PNG beside it")


if __name__ == "__main__":
    main()
