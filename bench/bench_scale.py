"""The scale curve (issue 12, item 5): one city of N crops, published straight into the store and searched
in this process through GalleryVersion.search (the shard's own call), for each precision preset, at
each N, against the exact search over the same rows measured in the same run.

    .venv/bin/python bench/bench_scale.py [--sizes 10000,100000,1000000] [--index ivf-pq]
                                          [--cache var/bench/projection] [--out var/bench/scale]

The city is Gardens Point's day_right frames among N − 200 distractors from bench/distractors.py's
generator (fitted on the training cities; bench/bench_distractors.py says how real they look, and they
are not trusted yet). The 200 frames lie 11 m apart along a line inside the distractors' 20 km square,
which is what the 1 km radius filter cuts. Queries: the night_right frames, the served 1280-d
descriptor. At each N: build seconds, disk bytes per crop, the anonymous memory the opened version adds
per crop, and per preset the p50/p99 per query descriptor, the 10-recall@10 against the exact search of
the same rows, and R@1 (±2 frames) with and without the radius, beside the exact search's.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_gardens_point import DEFAULT_DATA  # noqa: E402
from bench_projection import Unprojected, project  # noqa: E402
from distractors import CHUNK_ROWS, DistractorGenerator  # noqa: E402

from vpr.datasets import read_images  # noqa: E402
from vpr.gallery.index import search_params  # noqa: E402
from vpr.gallery.store import GalleryStore  # noqa: E402
from vpr.geo import offset_to_lat_lng  # noqa: E402
from vpr.models import load_model  # noqa: E402
from vpr.training.synthetic_data import training_cities  # noqa: E402

MODEL_ID = "bench-scale"
CENTRE = (45.0, 9.0)
HALF_SIDE_M = 10_000.0
FRAME_SPACING_M = 11.0
RADIUS_M = 1000.0
PRESETS = range(6)


def anonymous_rss(pid: int | str = "self") -> int:
    """The process's anonymous resident memory in bytes (its heap, not the page cache)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) * 1024
    return 0


def folder_bytes(folder: Path) -> int:
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())


def gallery_chunks(generator: DistractorGenerator, distractors: int, frames: np.ndarray, rng):
    """(items, descriptors) chunks: the distractors in generator chunks, then the Gardens Point frames."""
    for number, start in enumerate(range(0, distractors, CHUNK_ROWS)):
        rows = generator.chunk(number, min(CHUNK_ROWS, distractors - start))
        east, north = rng.uniform(-HALF_SIDE_M, HALF_SIDE_M, (2, len(rows)))
        lat, lng = offset_to_lat_lng(*CENTRE, east, north)
        keys = [f"d{start + i}" for i in range(len(rows))]
        yield [{"key": k, "path": k, "lat": float(a), "lng": float(b)} for k, a, b in zip(keys, lat, lng)], rows
    lat, lng = frame_positions(len(frames))
    items = [
        {"key": f"gp{i}", "path": f"gp{i}", "lat": float(a), "lng": float(b)} for i, (a, b) in enumerate(zip(lat, lng))
    ]
    yield items, frames


def frame_positions(count: int):
    return offset_to_lat_lng(*CENTRE, np.zeros(count), np.arange(count) * FRAME_SPACING_M)


def exact_search(generator, distractors: int, frames: np.ndarray, queries: np.ndarray, k: int):
    """Brute force over the same rows, the distractors regenerated chunk by chunk: (distances, positions)."""
    heap = faiss.ResultHeap(len(queries), k)
    for number, start in enumerate(range(0, distractors, CHUNK_ROWS)):
        rows = generator.chunk(number, min(CHUNK_ROWS, distractors - start))
        distances, positions = faiss.knn(queries, rows, k)
        heap.add_result(distances, positions + start)
    distances, positions = faiss.knn(queries, frames, k)
    heap.add_result(distances, positions + distractors)
    heap.finalize()
    return heap.D, heap.I


def r_at_1(top: np.ndarray, distractors: int, frames_q: np.ndarray, frames_db: np.ndarray) -> float:
    """Queries whose first hit is a Gardens Point frame within ±2 of theirs."""
    right = [p >= distractors and abs(frames_db[p - distractors] - f) <= 2 for p, f in zip(top, frames_q)]
    return float(np.mean(right))


def scale_store(size: int, out: Path, index_type: str, generator, frames: np.ndarray):
    """The city of `size` crops in its store under `out`, published unless a store of that size and index
    type is already there: (store, build seconds or None when reused)."""
    distractors = size - len(frames)
    store = GalleryStore(out / f"store-{size}")
    started, build_s = time.monotonic(), None
    built = store.current_version("scale") and store.manifest("scale")
    if not built or built["count"] != size or built["index_type"] != index_type:  # else a rerun reuses it
        # publish() takes items and descriptors as two iterables of chunks and asks them in turn: tee holds one
        first, second = itertools.tee(gallery_chunks(generator, distractors, frames, np.random.default_rng(size)))
        store.publish("scale", (items for items, _ in first), (rows for _, rows in second), MODEL_ID, index_type)
        build_s = time.monotonic() - started
    return store, build_s


def measure(size: int, args, generator, frames, frame_ids, queries, query_ids) -> dict:
    distractors = size - len(frames)
    store, build_s = scale_store(size, args.out, args.index, generator, frames)
    disk = folder_bytes(store.city_dir("scale"))
    before = anonymous_rss()
    gallery = store.open("scale")
    added = anonymous_rss() - before
    exact_d, exact_p = exact_search(generator, distractors, frames, queries, 10)
    lat, lng = frame_positions(len(frames))
    result = {
        "size": size,
        "index": gallery.index_type,
        "build_s": build_s,
        "disk_bytes_per_crop": disk / size,
        "anon_rss_bytes_per_crop": added / size,
        "exact_r@1": r_at_1(exact_p[:, 0], distractors, query_ids, frame_ids),
        "presets": {},
    }
    for preset in PRESETS:
        seconds, tops, recalls, radius_tops = [], [], [], []
        for q, query in enumerate(queries):
            began = time.perf_counter()
            hits = gallery.search(query[None], 10, MODEL_ID, precision=preset)[0]
            seconds.append(time.perf_counter() - began)
            found = [position for _, position in hits]
            tops.append(found[0] if found else -1)
            recalls.append(len(set(found) & set(exact_p[q].tolist())) / 10)
            true = int(np.searchsorted(frame_ids, query_ids[q]).clip(0, len(frames) - 1))
            circle = gallery.search(  # k = 10 as above: the approximate types re-score a multiple of k
                query[None], 10, MODEL_ID, center=(lat[true], lng[true]), radius_m=RADIUS_M, precision=preset
            )[0]
            radius_tops.append(circle[0][1] if circle else -1)
        result["presets"][preset] = {
            "p50_ms": 1e3 * float(np.percentile(seconds, 50)),
            "p99_ms": 1e3 * float(np.percentile(seconds, 99)),
            "10_recall@10": float(np.mean(recalls)),
            "r@1": r_at_1(np.array(tops), distractors, query_ids, frame_ids),
            "r@1_radius_1km": r_at_1(np.array(radius_tops), distractors, query_ids, frame_ids),
        }
        row = result["presets"][preset]
        print(
            f"{size:>9} {gallery.index_type:<7} preset {preset}: p50 {row['p50_ms']:7.2f} ms p99 {row['p99_ms']:7.2f} ms"
            f"  10-R@10 {row['10_recall@10']:.3f}  R@1 {row['r@1']:.3f} (exact {result['exact_r@1']:.3f})"
            f"  R@1 within 1 km {row['r@1_radius_1km']:.3f}",
            flush=True,
        )
    result["against_faiss"] = against_faiss(gallery, queries)
    for row in result["against_faiss"]:
        print(
            f"{size:>9} preset {row['preset']} batch {row['batch']:>2}: shard {row['shard_qps']:8.0f} q/s, "
            f"faiss {row['faiss_qps']:8.0f} q/s ({row['shard_qps'] / row['faiss_qps']:.2f}×)",
            flush=True,
        )
    built_in = "reused" if build_s is None else f"built in {build_s:.1f} s"
    print(
        f"{size:>9}: {built_in}; {result['disk_bytes_per_crop']:.0f} B/crop on disk; "
        f"{result['anon_rss_bytes_per_crop']:.0f} B/crop of anonymous memory once opened",
        flush=True,
    )
    return result


def against_faiss(gallery, queries: np.ndarray, k: int = 10) -> list[dict]:
    """Queries per second of the shard's search (GalleryVersion.search: the index, then exact re-scoring
    of the approximate types' candidates and the hits' positions) against faiss called directly on the
    same index with the same nprobe, one thread, for presets 0 and 5 and batches of 1 and 16."""
    out = []
    for preset in (0, 5):
        params = search_params(gallery.index, preset, None)
        for batch in (1, 16):
            chunks = [queries[i : i + batch] for i in range(0, len(queries) - batch + 1, batch)]
            began = time.perf_counter()
            for chunk in chunks:
                gallery.search(chunk, k, MODEL_ID, precision=preset)
            shard_s = time.perf_counter() - began
            began = time.perf_counter()
            for chunk in chunks:
                gallery.index.search(chunk, k, params=params)
            faiss_s = time.perf_counter() - began
            done = sum(len(chunk) for chunk in chunks)
            out.append({"preset": preset, "batch": batch, "shard_qps": done / shard_s, "faiss_qps": done / faiss_s})
    return out


def inputs(cache: Path, data: Path):
    """(generator, frames, frame ids, queries, query ids): the distractor generator fitted on the training
    cities, Gardens Point's day_right frames and its night_right queries, served descriptors cached in `cache`."""
    model = load_model()
    rows = Unprojected(model, cache / "unprojected.npz")
    training = training_cities(cache / "training", (1000, 1001, 1002, 1003))
    fit = project(rows.many([r.path for r in training.gallery + training.queries]), None)
    generator = DistractorGenerator.fit(fit, gallery=fit[: len(training.gallery)])
    database, night = read_images(data / "day_right.csv"), read_images(data / "night_right.csv")
    frames = project(rows.many([r.path for r in database]), None)
    queries = project(rows.many([r.path for r in night]), None)
    rows.save()
    frame_ids = np.array([int(r.extra["frame"]) for r in database])
    query_ids = np.array([int(r.extra["frame"]) for r in night])
    return generator, frames, frame_ids, queries, query_ids


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10000,100000,1000000")
    parser.add_argument("--index", default="ivf-pq")
    parser.add_argument("--cache", type=Path, default=Path("var/bench/projection"))
    parser.add_argument("--out", type=Path, default=Path("var/bench/scale"))
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    faiss.omp_set_num_threads(1)
    generator, frames, frame_ids, queries, query_ids = inputs(args.cache, args.data)
    report = [
        measure(int(size), args, generator, frames, frame_ids, queries, query_ids) for size in args.sizes.split(",")
    ]
    (args.out / "scale.json").write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "sizes": report}, indent=1))


if __name__ == "__main__":
    main()
