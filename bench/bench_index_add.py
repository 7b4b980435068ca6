"""Coding rows into IVF-PQ: faiss's own add against vpr.gallery.index.add_rows, on every core.

    .venv/bin/python bench/bench_index_add.py [--items 262144] [--dims 256,768,1280]

A build's filling and a revision's new rows both go through add_rows. For each --dims it trains one
IVF-PQ index as a city of 10^6 rows gets it (vpr.gallery.index.new_index: 4,000 lists, 128 one-byte
sub-quantisers), on bench_store's synthetic unit rows (coding costs the same whatever the rows), then
adds --items rows to two copies of it, in chunks of 65,536 as a build does: faiss's add (the baseline)
and add_rows, twice each, interleaved. Prints seconds and the ratio, checks that both copies give the
same top 10 for 200 queries, writes var/bench/index_add/bench_index_add.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import faiss
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_store import unit_rows  # noqa: E402
from vpr.gallery.index import add_rows, new_index, training_rows  # noqa: E402

OUT = ROOT / "var" / "bench" / "index_add"
CITY_ROWS = 1_000_000  # the index is sized for a city of this many rows
CHUNK = 1 << 16


def filled(index: faiss.Index, rows: np.ndarray, add) -> tuple[faiss.Index, float]:
    copy = faiss.clone_index(index)
    started = time.perf_counter()
    for start in range(0, len(rows), CHUNK):
        add(copy, rows[start : start + CHUNK])
    return copy, time.perf_counter() - started


def measure(items: int, dim: int) -> dict:
    rng = np.random.default_rng(dim)
    index = new_index("ivf-pq", CITY_ROWS, dim)
    index.train(unit_rows(rng, training_rows(index, CITY_ROWS), dim))
    rows = unit_rows(rng, items, dim)
    seconds = {"faiss": [], "add_rows": []}
    for _ in range(2):
        theirs, took = filled(index, rows, lambda i, r: i.add(r))
        seconds["faiss"].append(took)
        ours, took = filled(index, rows, add_rows)
        seconds["add_rows"].append(took)
    theirs.nprobe = ours.nprobe = 64
    queries = rows[:200]
    same = float(np.mean(theirs.search(queries, 10)[1] == ours.search(queries, 10)[1]))
    return {
        "dim": dim,
        "items": items,
        "lists": index.nlist,
        "sub_quantisers": index.pq.M,
        "sub_dims": index.pq.dsub,
        "faiss_s": min(seconds["faiss"]),
        "add_rows_s": min(seconds["add_rows"]),
        "same_top10": same,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--items", type=int, default=4 * CHUNK)
    parser.add_argument("--dims", default="256,768,1280")
    args = parser.parse_args()
    faiss.omp_set_num_threads(os.cpu_count() or 1)  # a build uses every core, as `vpr gallery build` does
    report = []
    print(f"{args.items:,} rows into IVF-PQ sized for {CITY_ROWS:,}; seconds, the better of two; baseline: faiss's add")
    print(
        f"{'dim':>5}{'lists':>7}{'M × dsub':>10}{'faiss s':>9}{'add_rows s':>12}{'faiss / add_rows':>18}{'same top 10':>13}"
    )
    for dim in (int(d) for d in args.dims.split(",")):
        r = measure(args.items, dim)
        report.append(r)
        shape = f"{r['sub_quantisers']} × {r['sub_dims']}"
        print(
            f"{dim:>5}{r['lists']:>7}{shape:>10}{r['faiss_s']:>9.1f}"
            f"{r['add_rows_s']:>12.1f}{r['faiss_s'] / r['add_rows_s']:>17.2f}×{r['same_top10']:>13.3f}",
            flush=True,
        )
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "bench_index_add.json").write_text(
        json.dumps(
            {"benchmark": "index_add", "date": time.strftime("%Y-%m-%d"), "settings": vars(args), "dims": report}
        )
    )
    print(f"wrote {(OUT / 'bench_index_add.json').relative_to(ROOT)}")


if __name__ == "__main__":
    main()
