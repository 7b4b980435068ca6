"""Gallery store at scale: a streamed publish, disk for 3 versions 1 % apart, memory after open and in a swap.

    .venv/bin/python bench/bench_store.py [--items 1000000] [--dim 256] [--index-type flat] [--change 0.01]

Publishes --items synthetic unit descriptors (float32) with their item columns straight from a
generator of chunks, then two versions that each remove and add --change of the rows (through
`GalleryStore.revise`, as builds do). Memory is measured in fresh processes: anonymous RSS
(/proc/self/status RssAnon, what a second copy would cost; file-backed pages of shared segments are
page cache) after opening one version and searching it, and its peak while a second version is
opened beside the first, as the shard swaps (an IVF-PQ index's search table moving from the old to
the new, vpr.gallery.store.move_search_table; a search meanwhile runs without it, timed too). The
baseline, measured in the same run on --baseline-items rows, is the store's former all-in-RAM path:
a faiss IndexFlatL2 holding every descriptor plus the items as a list of dicts, twice during a swap.
With an IVF --index-type the revisions carry their parent's index over
(vpr.gallery.index.carried_index); a third revision, trained afresh as every revision was before, is
their baseline, and the 10-recall@10 of both indexes against brute force over the same rows is
printed beside them. Prints a table and writes var/bench/bench_store.json. Goal: 3 versions ≤ 1.2 × one version on disk.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vpr.gallery.index import search_table_bytes  # noqa: E402
from vpr.gallery.store import GalleryStore, move_search_table  # noqa: E402

MODEL_ID = "bench-model"
CITY = "bench"
CHUNK = 1 << 16


def status_kb(field: str) -> int:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


class PeakAnon:
    """The highest RssAnon (bytes) seen while the block runs, sampled every few milliseconds."""

    def __enter__(self):
        self.start = status_kb("RssAnon") * 1024
        self.peak = self.start // 1024
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self):
        while not self._done.wait(0.005):
            self.peak = max(self.peak, status_kb("RssAnon"))

    def __exit__(self, *exc):
        self._done.set()
        self._thread.join()
        self.peak = max(self.peak, status_kb("RssAnon")) * 1024


def unit_rows(rng: np.random.Generator, count: int, dim: int) -> np.ndarray:
    rows = rng.standard_normal((count, dim), dtype=np.float32)
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    return rows


def item_columns(start: int, count: int) -> pa.Table:
    index = np.arange(start, start + count)
    return pa.table(
        {
            "key": [f"p{i}_0" for i in index],
            "path": [f"/data/bench/crops/{i // 1000:05d}/{i:08d}.jpg" for i in index],
            "lat": 45.0 + (index % 4000) * 2.5e-5,
            "lng": 7.6 + (index // 4000 % 4000) * 3.5e-5,
            "city": [CITY] * count,
            "date": ["2016-09"] * count,
            "heading": (index % 7) * (360 / 7),
            "pano_id": [f"p{i}" for i in index],
            "crop_index": index % 7,
            "pano_path": [f"/data/bench/panoramas/{i // 1000:05d}/{i:08d}.jpg" for i in index],
        }
    )


def chunks(start: int, count: int, dim: int, seed: int):
    """(items, descriptors) generators: the caller never holds more than one chunk."""
    bounds = [(s, min(CHUNK, start + count - s)) for s in range(start, start + count, CHUNK)]
    rng = np.random.default_rng(seed)
    return (item_columns(s, n) for s, n in bounds), (unit_rows(rng, n, dim) for _, n in bounds)


def disk_bytes(folder: Path) -> int:
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())


def measure_open(root: str, versions: list[str], dim: int) -> dict:
    """In a fresh process: anonymous RSS after opening (and searching) one version, and its peak while
    the next is opened and searched beside it as the shard swaps: opened without its search table,
    which then moves over from the old (vpr.gallery.store.move_search_table)."""
    store = GalleryStore(root)
    queries = unit_rows(np.random.default_rng(9), 5, dim)

    def search_ms(version) -> float:
        started = time.perf_counter()
        for query in queries:
            version.search(query, 10, MODEL_ID)
        return (time.perf_counter() - started) / len(queries) * 1000

    start = status_kb("RssAnon") * 1024
    old = store.open(CITY, versions[0])
    old.search(queries, 10, MODEL_ID)
    opened = status_kb("RssAnon") * 1024
    table_bytes = search_table_bytes(old.index) or 0
    searched_ms = search_ms(old)
    with PeakAnon() as swap:
        new = store.open(CITY, versions[1], search_table=False)
        new.search(queries, 10, MODEL_ID)
        without_table_ms = search_ms(new)
        started = time.perf_counter()
        move_search_table(old, new)
        move_s = time.perf_counter() - started
        new.search(queries, 10, MODEL_ID)
    return {
        "count": len(old.items),
        "anon_after_open": opened - start,
        "anon_peak_swap": swap.peak - start,
        "rss_file_after_swap": status_kb("RssFile") * 1024,
        "search_table_bytes": table_bytes,
        "search_ms": searched_ms,
        "search_ms_without_table": without_table_ms,
        "move_search_table_s": move_s,
        "held": [old.version, new.version],
    }


def measure_baseline(count: int, dim: int) -> dict:
    """In a fresh process: the former path, an in-RAM IndexFlatL2 and the items as dicts, twice over."""
    import faiss

    queries = unit_rows(np.random.default_rng(9), 5, dim)
    start = status_kb("RssAnon") * 1024

    def load():
        index, items = faiss.IndexFlatL2(dim), []
        for table, descriptors in zip(*chunks(0, count, dim, seed=1)):
            index.add(descriptors)
            items.extend(table.to_pylist())
        return index, items

    with PeakAnon() as swap:
        old = load()
        opened = status_kb("RssAnon") * 1024
        new = load()
    started = time.perf_counter()
    for query in queries:
        old[0].search(query[None], 10)
    search_s = (time.perf_counter() - started) / len(queries)
    del new
    return {
        "count": count,
        "anon_after_open": opened - start,
        "anon_peak_swap": swap.peak - start,
        "search_ms": search_s * 1000,
    }


def ten_recall_at_ten(store: GalleryStore, version: str, dim: int) -> float:
    """10-recall@10 of a version's index (preset 5) against brute force over its rows, 100 queries."""
    import faiss

    opened = store.open(CITY, version)
    queries = unit_rows(np.random.default_rng(9), 100, dim)
    exact = faiss.IndexFlatL2(dim)
    for chunk in opened.segments.live_chunks(CHUNK):
        exact.add(chunk)
    _, truth = exact.search(queries, 10)
    found = [[p for _, p in hits] for hits in opened.search(queries, 10, MODEL_ID, precision=5)]
    return float(np.mean([len(set(f) & set(t)) / 10 for f, t in zip(found, truth.tolist())]))


def revise_retrained(store: GalleryStore, args, changed: int, rng) -> dict:
    """One more revision of the same size with the index trained afresh (retrain_after=0), and the
    recall of the last carried index against it."""
    carried = store.current_version(CITY)
    doomed = [f"p{i}" for i in rng.choice(args.items, changed, replace=False)]
    items, descriptors = chunks(args.items + 3 * changed, changed, args.dim, seed=13)
    afresh = GalleryStore(store.root, keep=store.keep, retrain_after=0.0)
    started = time.perf_counter()
    afresh.revise(CITY, items, descriptors, remove=doomed)
    seconds = time.perf_counter() - started
    return {
        "revise_s": seconds,
        "recall_carried": ten_recall_at_ten(store, carried, args.dim),
        "recall_retrained": ten_recall_at_ten(store, store.current_version(CITY), args.dim),
        "carried_training": store.manifest(CITY, carried)["index_training"],
    }


def in_child(function: str, *arguments) -> dict:
    code = f"import json, sys; sys.path.insert(0, {str(ROOT)!r}); from bench.bench_store import {function}; "
    code += f"print(json.dumps({function}(*json.loads(sys.argv[1]))))"
    done = subprocess.run(
        [sys.executable, "-c", code, json.dumps(arguments)], check=True, capture_output=True, text=True, cwd=ROOT
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--items", type=int, default=1_000_000)
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--index-type", default="flat")
    parser.add_argument("--change", type=float, default=0.01, help="fraction of rows removed and added per version")
    parser.add_argument("--baseline-items", type=int, default=200_000, help="rows for the all-in-RAM baseline")
    parser.add_argument("--root", type=Path, default=None, help="store folder (default: a temporary one)")
    args = parser.parse_args()

    folder = Path(tempfile.mkdtemp(prefix="bench-store-", dir=args.root))
    try:
        store = GalleryStore(folder / "store", keep=3)
        started = time.perf_counter()
        with PeakAnon() as build:
            items, descriptors = chunks(0, args.items, args.dim, seed=1)
            store.publish(CITY, items, descriptors, MODEL_ID, args.index_type)
        build_s = time.perf_counter() - started
        one_version = disk_bytes(store.city_dir(CITY))
        changed = max(1, int(args.items * args.change))
        rng = np.random.default_rng(2)
        revise_s = []
        for step in (1, 2):
            doomed = [f"p{i}" for i in rng.choice(args.items, changed, replace=False)]
            items, descriptors = chunks(args.items + step * changed, changed, args.dim, seed=10 + step)
            started = time.perf_counter()
            store.revise(CITY, items, descriptors, remove=doomed)
            revise_s.append(time.perf_counter() - started)
        three_versions = disk_bytes(store.city_dir(CITY))
        retrained = None
        if args.index_type.startswith("ivf"):
            retrained = revise_retrained(store, args, changed, rng)
        versions = store.versions(CITY)
        opened = in_child("measure_open", str(store.root), versions[-2:], args.dim)
        baseline = in_child("measure_baseline", min(args.baseline_items, args.items), args.dim)
    finally:
        shutil.rmtree(folder, ignore_errors=True)

    n, b = opened["count"], baseline["count"]
    rows = [
        ("disk bytes/crop, 1 version", one_version / args.items, None),
        ("disk bytes/crop, 3 versions", three_versions / n, one_version / args.items),
        ("anon RSS bytes/crop after open", opened["anon_after_open"] / n, baseline["anon_after_open"] / b),
        ("peak anon RSS bytes/crop, swap", opened["anon_peak_swap"] / n, baseline["anon_peak_swap"] / b),
        ("search ms/query per 1M crops", opened["search_ms"] * 1e6 / n, baseline["search_ms"] * 1e6 / b),
    ]
    print(
        f"\n{args.items} crops × {args.dim}-d, {args.index_type}; versions {args.change:.0%} apart; "
        f"baseline: all-in-RAM IndexFlatL2 + item dicts on {b} crops, measured in this run\n"
    )
    print(f"{'':<34}{'store':>14}{'baseline':>14}{'ratio':>9}")
    table = []
    for name, value, base in rows:
        ratio = value / base if base else None
        table.append({"what": name, "store": value, "baseline": base, "ratio": ratio})
        print(
            f"{name:<34}{value:>14.1f}{'' if base is None else f'{base:>14.1f}':>14}"
            f"{'' if ratio is None else f'{ratio:>9.3f}':>9}"
        )
    disk_ratio = three_versions / one_version
    print(
        f"\nstreamed publish {build_s:.1f} s ({args.items / build_s:,.0f} crops/s), peak anon RSS growth "
        f"{(build.peak - build.start) / 2**20:,.0f} MiB; revisions {', '.join(f'{s:.1f}' for s in revise_s)} s"
    )
    print(
        f"3 versions = {disk_ratio:.3f} × one version on disk (goal ≤ 1.2: {'met' if disk_ratio <= 1.2 else 'NOT met'}); "
        f"file-backed RSS after the swap {opened['rss_file_after_swap'] / 2**20:,.0f} MiB (shared page cache)"
    )
    if opened["search_table_bytes"]:
        print(
            f"IVF-PQ search table {opened['search_table_bytes'] / n:.1f} bytes/crop, held once in the swap, moved "
            f"in {opened['move_search_table_s']:.2f} s; a search meanwhile {opened['search_ms_without_table']:.2f} "
            f"ms/query against {opened['search_ms']:.2f} with it "
            f"({opened['search_ms_without_table'] / opened['search_ms']:.2f}×)"
        )
    if retrained:
        print(
            f"revision trained afresh (the baseline) {retrained['revise_s']:.1f} s: carried revisions "
            f"{retrained['revise_s'] / max(revise_s):.1f}× faster; 10-recall@10 at preset 5 "
            f"{retrained['recall_carried']:.3f} carried ({retrained['carried_training']}) vs "
            f"{retrained['recall_retrained']:.3f} retrained"
        )
    out = ROOT / "var" / "bench"
    out.mkdir(parents=True, exist_ok=True)
    report = {
        "benchmark": "store",
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "rows": table,
        "build_s": build_s,
        "build_peak_anon_growth_bytes": build.peak - build.start,
        "revise_s": revise_s,
        "retrained_revision": retrained,
        "disk_bytes": {"one_version": one_version, "three_versions": three_versions},
        "three_versions_over_one": disk_ratio,
        "goal_three_versions_over_one": 1.2,
        "open": opened,
        "baseline": baseline,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    (out / "bench_store.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out / 'bench_store.json'}")


if __name__ == "__main__":
    main()
