"""Re-scoring from a city larger than the page cache: per-preset p50/p99 per query descriptor of a store
bench_scale built (10^7 crops: `bench/bench_scale.py --sizes 100000 --country`), through
GalleryVersion.search on one thread, with SegmentSet's page prefetch off (the baseline: each candidate
row faults in alone) and on, each after dropping the page cache (root only). Recall does not depend on
the prefetch: bench_scale prints it. Also the anonymous memory opening the city adds, per crop.

    .venv/bin/python bench/bench_prefetch.py [--store var/bench/scale/store-compact-10000000]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_scale import DEFAULT_DATA, anonymous_rss, distractor_copies, inputs  # noqa: E402

from vpr.gallery.segments import SegmentSet  # noqa: E402
from vpr.gallery.store import GalleryStore  # noqa: E402


def cold() -> None:
    subprocess.run("sync; echo 1 > /proc/sys/vm/drop_caches", shell=True, check=True)


def timed(gallery, model_id: str, label: str, preset: int, queries: np.ndarray) -> float:
    seconds = []
    for query in queries:
        began = time.perf_counter()
        gallery.search(query[None], 10, model_id, precision=preset)
        seconds.append(time.perf_counter() - began)
    p50 = 1e3 * float(np.percentile(seconds, 50))
    print(
        f"{label:>12} preset {preset}: p50 {p50:7.2f} ms  p99 {1e3 * np.percentile(seconds, 99):7.2f} ms"
        f"  ({len(queries)} queries)",
        flush=True,
    )
    return p50


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, default=Path("var/bench/scale/store-compact-10000000"))
    parser.add_argument("--cache", type=Path, default=Path("var/bench/projection"))
    args = parser.parse_args()
    faiss.omp_set_num_threads(1)  # as bench_scale: searches on one thread
    space, generator, match, frames, *_, queries, _ = inputs(args.cache, DEFAULT_DATA, "compact")
    store = GalleryStore(args.store)
    size = store.manifest("scale")["count"]
    copies = distractor_copies(generator, match, size, size - len(frames))
    stored = np.concatenate([space.stored(queries), space.stored(copies)]).astype(np.float32)
    before, began = anonymous_rss(), time.monotonic()
    gallery = store.open("scale")
    model_id = gallery.manifest["model_id"]  # this run's fit of the projection may differ in its last bits
    gallery.search(stored[:1], 10, model_id, precision=0)
    added = anonymous_rss() - before
    print(f"{size:,} crops opened in {time.monotonic() - began:.0f} s; {added / size:.0f} B/crop of anonymous memory")
    prefetch = SegmentSet._prefetch
    cold()
    SegmentSet._prefetch = lambda self, block, rows: None
    baseline = timed(gallery, model_id, "no prefetch", 0, stored[::2])
    cold()
    SegmentSet._prefetch = prefetch
    print(
        f"preset 0 p50, prefetch against none: {baseline / timed(gallery, model_id, 'prefetch', 0, stored[::2]):.1f}×"
    )
    cold()
    for preset in range(6):
        timed(gallery, model_id, "prefetch", preset, stored)


if __name__ == "__main__":
    main()
