"""The scale curve (issue 12, item 5): one city of N crops, published straight into the store and searched
in this process through GalleryVersion.search (the shard's own call), for each precision preset, at
each N, against the exact search over the same rows measured in the same run.

    .venv/bin/python bench/bench_scale.py [--sizes 10000,100000,1000000] [--country] [--space served|compact]
                                          [--index ivf-pq] [--cache var/bench/projection] [--out var/bench/scale]

The city is Gardens Point's day_right frames among N − 200 distractors from bench/distractors.py's
generator (fitted on the training cities rendered as galleries are; bench/bench_distractors.py says how
real they look). The 200 frames lie 11 m apart along a line inside the distractors' 20 km square,
which is what the 1 km radius filter cuts. Queries: the night_right frames.

The generator draws every scale's descriptor before any projection (2 × 1280-d), so one distractor
gives both the served 1280-d descriptor and, with --space compact, the compact model's (the projection
`vpr compact` fits, PCA to 768-d with a quarter of a whitening, fitted here the same way on the same training cities). The
city is stored in the space named; the end-to-end R@1 is measured against brute force over the full
1280-d descriptors of the same rows. --country adds the 10^7 point (an hour or more here).

At each N: build seconds, disk bytes per crop, the anonymous memory opening the version adds to a fresh
process, per crop, and per preset the p50/p99 per query descriptor, the 10-recall@10 against the exact
search of the same rows in the stored space, and R@1 (±2 frames) with and without the radius, beside the
exact searches'. The night queries' neighbours are Gardens Point frames, which the synthetic distractors
do not resemble, so their recall says little about the index; the recall reported first is that of 200
queries copied from distractors with noise, at the median distance of a real query from its match
(distractors.near_copies), whose neighbours are distractors, and their 1-recall@1 (the approximate first
hit is brute force's). p50 and p99 are over both query sets.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_gardens_point import DEFAULT_DATA  # noqa: E402
from bench_projection import Unprojected, project  # noqa: E402
from distractors import CHUNK_ROWS, DistractorGenerator, fitted_generator, match_distance, near_copies  # noqa: E402

from vpr.datasets import read_images  # noqa: E402
from vpr.gallery.index import rescored_count, search_params  # noqa: E402
from vpr.gallery.store import GalleryStore  # noqa: E402
from vpr.geo import offset_to_lat_lng  # noqa: E402
from vpr.models import load_model  # noqa: E402
from vpr.models.projection import fit_pca  # noqa: E402
from vpr.training.compact import COMPACT_DIM, COMPACT_SEEDS, COMPACT_WHITEN  # noqa: E402
from vpr.training.synthetic_data import training_cities  # noqa: E402

COUNTRY_SIZE = 10_000_000
GENERATED_QUERIES = 200
CENTRE = (45.0, 9.0)
HALF_SIDE_M = 10_000.0
FRAME_SPACING_M = 11.0
RADIUS_M = 1000.0
PRESETS = range(6)
# against_faiss's re-scoring baseline holds the vectors in RAM: 3 GB at 10^6 crops of 768-d float32
REFINED_UP_TO = 1_000_000


def anonymous_rss(pid: int | str = "self") -> int:
    """The process's anonymous resident memory in bytes (its heap, not the page cache)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) * 1024
    return 0


def opened_memory(root: Path, model_id: str) -> int:
    """The anonymous memory that opening the city and one search add to a fresh process, as to a shard's:
    in the process that built the store, freed build memory would be reused and hide it."""
    code = (
        "import sys, numpy as np; from bench_scale import anonymous_rss; from vpr.gallery.store import GalleryStore;"
        "before = anonymous_rss(); gallery = GalleryStore(sys.argv[1]).open('scale');"
        "gallery.search(np.ones((1, gallery.index.d), np.float32), 10, sys.argv[2], precision=0);"
        "print(anonymous_rss() - before)"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(root.resolve()), model_id],
        cwd=Path(__file__).resolve().parent,
        capture_output=True,
        text=True,
        check=True,
    )
    return int(done.stdout.split()[-1])


def folder_bytes(folder: Path) -> int:
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())


class Space:
    """The descriptor space a city is stored in: the served 1280-d descriptor, or the compact model's
    projection of every scale's descriptor. Rows come as (N, S, D): each scale's, before any projection."""

    def __init__(self, name: str, projection: tuple[np.ndarray, np.ndarray] | None):
        self.name, self.projection = name, projection
        # the id names the projection's weights, as a served model's does: a store built under another fit
        # is rebuilt (scale_store), never searched with queries of this one
        weights = b"" if projection is None else b"".join(np.ascontiguousarray(x).tobytes() for x in projection)
        self.model_id = f"bench-scale-{name}-{hashlib.sha256(weights).hexdigest()[:12]}"

    def stored(self, rows: np.ndarray) -> np.ndarray:
        return project(rows, self.projection)

    @staticmethod
    def full(rows: np.ndarray) -> np.ndarray:
        return project(rows, None)


def distractor_chunks(generator: DistractorGenerator, distractors: int):
    """The distractors chunk by chunk, (rows, S, D): the same rows on every pass."""
    for rows in generator.rows(distractors):
        yield rows.reshape(len(rows), generator.parts, generator.dim // generator.parts)


class Exact:
    """Brute force over a city's rows as they stream past (the distractors, then the frames), in the stored
    space and in the full 1280-d one, so that a build computes it on the way instead of a second pass."""

    def __init__(self, space: Space, queries: np.ndarray, k: int):
        self.views = {"stored": space.stored}
        if space.projection is not None:
            self.views["full"] = space.full
        self.queries = {name: view(queries) for name, view in self.views.items()}
        self.heaps = {name: faiss.ResultHeap(len(queries), k) for name in self.views}
        self.start, self.seconds = 0, 0.0

    def add(self, rows: np.ndarray, stored: np.ndarray | None = None) -> None:
        """`rows` (n, S, D); `stored`, their stored-space descriptors when the caller has them already."""
        began = time.monotonic()
        for name, view in self.views.items():
            seen = stored if name == "stored" and stored is not None else view(rows)
            distances, positions = faiss.knn(self.queries[name], seen, self.heaps[name].k)
            self.heaps[name].add_result(distances, positions + self.start)
        self.start += len(rows)
        self.seconds += time.monotonic() - began

    def positions(self) -> dict[str, np.ndarray]:
        """{"stored": positions, "full": positions}, (Q, k) each (the same in the served space)."""
        found = {}
        for name, heap in self.heaps.items():
            heap.finalize()
            found[name] = heap.I
        found.setdefault("full", found["stored"])
        return found


def city_rows(generator: DistractorGenerator, distractors: int, frames: np.ndarray):
    """The city's rows chunk by chunk, (rows, S, D): the distractors, then the Gardens Point frames."""
    yield from distractor_chunks(generator, distractors)
    yield frames


def exact_search(generator, distractors: int, frames: np.ndarray, queries: np.ndarray, space: Space, k: int):
    """Brute force over the same rows, the distractors regenerated chunk by chunk (Exact.positions)."""
    exact = Exact(space, queries, k)
    for rows in city_rows(generator, distractors, frames):
        exact.add(rows)
    return exact.positions()


def stored_chunks(
    generator: DistractorGenerator, distractors: int, frames: np.ndarray, space: Space, exact: Exact | None = None
):
    """The city's descriptors chunk by chunk in the stored space: the distractors, then the Gardens Point
    frames, each chunk also handed to `exact` when given."""
    for rows in city_rows(generator, distractors, frames):
        stored = space.stored(rows)
        if exact is not None:
            exact.add(rows, stored)
        yield stored


def item_chunks(distractors: int, frames: int, rng):
    """The items of stored_chunks' chunks, chunk for chunk: distractors anywhere in the square, then the
    frames along their line."""
    for start in range(0, distractors, CHUNK_ROWS):
        east, north = rng.uniform(-HALF_SIDE_M, HALF_SIDE_M, (2, min(CHUNK_ROWS, distractors - start)))
        lat, lng = offset_to_lat_lng(*CENTRE, east, north)
        yield [
            {"key": f"d{start + i}", "path": f"d{start + i}", "lat": float(a), "lng": float(b)}
            for i, (a, b) in enumerate(zip(lat, lng))
        ]
    lat, lng = frame_positions(frames)
    yield [
        {"key": f"gp{i}", "path": f"gp{i}", "lat": float(a), "lng": float(b)} for i, (a, b) in enumerate(zip(lat, lng))
    ]


def frame_positions(count: int):
    return offset_to_lat_lng(*CENTRE, np.zeros(count), np.arange(count) * FRAME_SPACING_M)


def r_at_1(top: np.ndarray, distractors: int, frames_q: np.ndarray, frames_db: np.ndarray) -> float:
    """Queries whose first hit is a Gardens Point frame within ±2 of theirs."""
    right = [p >= distractors and abs(frames_db[p - distractors] - f) <= 2 for p, f in zip(top, frames_q)]
    return float(np.mean(right))


def scale_store(
    size: int, out: Path, index_type: str, generator, frames: np.ndarray, space: Space, exact: Exact | None = None
):
    """The city of `size` crops in its store under `out`, published unless a store of that size, index
    type and space is already there: (store, build seconds or None when reused). A build hands every
    chunk to `exact` on the way; its time is not counted in the build's."""
    distractors = size - len(frames)
    store = GalleryStore(out / f"store-{space.name}-{size}")
    started, build_s = time.monotonic(), None
    built = store.current_version("scale") and store.manifest("scale")
    same = built and (built["count"], built["index_type"], built["model_id"]) == (size, index_type, space.model_id)
    if not same:  # else a rerun reuses it
        if built:  # another size, index or fit: its versions would count in the disk per crop
            shutil.rmtree(store.city_dir("scale"))
        # two independent streams, which publish() asks in turn: itertools.tee between them would keep up to
        # 57 chunks alive (CPython frees its buffer 57 values at a time), 11 GB at 10^7
        items = item_chunks(distractors, len(frames), np.random.default_rng(size))
        descriptors = stored_chunks(generator, distractors, frames, space, exact)
        faiss.omp_set_num_threads(os.cpu_count() or 1)  # a build uses every core, as `vpr gallery build` does
        try:
            store.publish("scale", items, descriptors, space.model_id, index_type)
        finally:
            faiss.omp_set_num_threads(1)
        build_s = time.monotonic() - started - (exact.seconds if exact is not None else 0.0)
    return store, build_s


def distractor_copies(generator: DistractorGenerator, match: float, size: int, distractors: int) -> np.ndarray:
    """GENERATED_QUERIES copies of the first chunk's distractors (a city of `size` picks the same ones on every
    run), at `match` from them (distractors.near_copies), (Q, S, D)."""
    sources = generator.chunk(0, min(CHUNK_ROWS, distractors))
    picked = np.random.default_rng(size).choice(len(sources), GENERATED_QUERIES, replace=False)
    return near_copies(generator, sources[picked], match).reshape(GENERATED_QUERIES, generator.parts, -1)


def measure(size: int, args, space: Space, generator, match, frames, frame_ids, queries, query_ids) -> dict:
    distractors = size - len(frames)
    # Gardens Point's night queries find Gardens Point frames, unlike the synthetic distractors, which makes
    # the index's job easy; copies of distractors at a real query's distance from its match test it among them
    copies = distractor_copies(generator, match, size, distractors)
    exact = Exact(space, np.concatenate([queries, copies]), 10)
    store, build_s = scale_store(size, args.out, args.index, generator, frames, space, exact)
    if build_s is None:  # a reused store: the brute force takes its own pass over the regenerated rows
        for rows in city_rows(generator, distractors, frames):
            exact.add(rows)
    exact = exact.positions()
    exact_copies = exact["stored"][len(queries) :]
    exact = {name: found[: len(queries)] for name, found in exact.items()}
    disk = folder_bytes(store.city_dir("scale"))
    added = opened_memory(store.root, space.model_id)
    gallery = store.open("scale")
    stored_queries, stored_copies = space.stored(queries), space.stored(copies)
    lat, lng = frame_positions(len(frames))
    result = {
        "size": size,
        "space": space.name,
        "dim": int(stored_queries.shape[1]),
        "index": gallery.index_type,
        "build_s": build_s,
        "disk_bytes_per_crop": disk / size,
        "anon_rss_bytes_per_crop": added / size,
        "exact_r@1": r_at_1(exact["full"][:, 0], distractors, query_ids, frame_ids),
        "exact_stored_r@1": r_at_1(exact["stored"][:, 0], distractors, query_ids, frame_ids),
        "presets": {},
    }
    for preset in PRESETS:
        seconds, tops, recalls, radius_tops = [], [], [], []
        for q, query in enumerate(stored_queries):
            began = time.perf_counter()
            hits = gallery.search(query[None], 10, space.model_id, precision=preset)[0]
            seconds.append(time.perf_counter() - began)
            found = [position for _, position in hits]
            tops.append(found[0] if found else -1)
            recalls.append(len(set(found) & set(exact["stored"][q].tolist())) / 10)
            true = int(np.searchsorted(frame_ids, query_ids[q]).clip(0, len(frames) - 1))
            circle = gallery.search(  # k = 10 as above: the approximate types re-score a multiple of k
                query[None], 10, space.model_id, center=(lat[true], lng[true]), radius_m=RADIUS_M, precision=preset
            )[0]
            radius_tops.append(circle[0][1] if circle else -1)
        copy_recalls, copy_firsts = [], []
        for q, query in enumerate(stored_copies):
            began = time.perf_counter()
            hits = gallery.search(query[None], 10, space.model_id, precision=preset)[0]
            seconds.append(time.perf_counter() - began)
            copy_recalls.append(len({p for _, p in hits} & set(exact_copies[q].tolist())) / 10)
            copy_firsts.append(bool(hits) and hits[0][1] == exact_copies[q][0])
        result["presets"][preset] = {
            "p50_ms": 1e3 * float(np.percentile(seconds, 50)),
            "p99_ms": 1e3 * float(np.percentile(seconds, 99)),
            "10_recall@10": float(np.mean(copy_recalls)),
            "1_recall@1": float(np.mean(copy_firsts)),
            "10_recall@10_gardens_point": float(np.mean(recalls)),
            "r@1": r_at_1(np.array(tops), distractors, query_ids, frame_ids),
            "r@1_radius_1km": r_at_1(np.array(radius_tops), distractors, query_ids, frame_ids),
        }
        row = result["presets"][preset]
        print(
            f"{size:>9} {gallery.index_type:<7} preset {preset}: p50 {row['p50_ms']:7.2f} ms p99 {row['p99_ms']:7.2f} ms"
            f"  10-R@10 {row['10_recall@10']:.3f} (Gardens Point {row['10_recall@10_gardens_point']:.3f})"
            f"  1-R@1 {row['1_recall@1']:.3f}"
            f"  R@1 {row['r@1']:.3f} (exact {result['exact_stored_r@1']:.3f},"
            f" full 1280-d {result['exact_r@1']:.3f})"
            f"  R@1 within 1 km {row['r@1_radius_1km']:.3f}",
            flush=True,
        )
    result["against_faiss"] = against_faiss(gallery, stored_queries, space.model_id)
    for row in result["against_faiss"]:
        refined = row.get("faiss_refined_qps")
        print(
            f"{size:>9} preset {row['preset']} batch {row['batch']:>2}: shard {row['shard_qps']:8.0f} q/s, "
            f"faiss {row['faiss_qps']:8.0f} q/s ({row['shard_qps'] / row['faiss_qps']:.2f}×)"
            + ("" if refined is None else f", faiss re-scoring {refined:8.0f} q/s ({row['shard_qps'] / refined:.2f}×)"),
            flush=True,
        )
    built_in = "reused" if build_s is None else f"built in {build_s:.1f} s"
    print(
        f"{size:>9}: {built_in}; {result['disk_bytes_per_crop']:.0f} B/crop on disk; "
        f"{result['anon_rss_bytes_per_crop']:.0f} B/crop of anonymous memory once opened",
        flush=True,
    )
    return result


def against_faiss(gallery, queries: np.ndarray, model_id: str, k: int = 10) -> list[dict]:
    """Queries per second of the shard's search (GalleryVersion.search: the index, then exact re-scoring
    of the approximate types' candidates and the hits' positions) against faiss called directly on the
    same index with the same nprobe, one thread, for presets 0 and 5 and batches of 1 and 16. faiss runs
    twice: bare (k hits ranked by the codes), and, up to REFINED_UP_TO rows, doing the shard's work in
    faiss's own way (IndexRefine over a flat index: the same candidates re-scored from a copy of the vectors in RAM)."""
    refined = refine_flat(gallery) if gallery.index.ntotal <= REFINED_UP_TO else None
    out = []
    for preset in (0, 5):
        params = search_params(gallery.index, preset, None)
        factor = rescored_count(k, preset, gallery.index.ntotal) / k
        for batch in (1, 16):
            chunks = [queries[i : i + batch] for i in range(0, len(queries) - batch + 1, batch)]
            row = {"preset": preset, "batch": batch}
            row["shard_qps"] = queries_per_second(
                chunks, lambda chunk: gallery.search(chunk, k, model_id, precision=preset)
            )
            row["faiss_qps"] = queries_per_second(chunks, lambda chunk: gallery.index.search(chunk, k, params=params))
            if refined is not None:
                refine = faiss.IndexRefineSearchParameters(k_factor=factor, base_index_params=params)
                row["faiss_refined_qps"] = queries_per_second(
                    chunks, lambda chunk: refined.search(chunk, k, params=refine)
                )
            out.append(row)
    return out


def refine_flat(gallery) -> faiss.IndexRefine:
    """The version's index behind faiss's exact re-scoring, over a copy of its stored vectors in RAM."""
    flat = faiss.IndexFlatL2(gallery.index.d)
    for start in range(0, gallery.index.ntotal, CHUNK_ROWS):
        positions = np.arange(start, min(start + CHUNK_ROWS, gallery.index.ntotal))
        flat.add(np.ascontiguousarray(gallery.descriptors(positions), np.float32))
    refined = faiss.IndexRefine(gallery.index, flat)  # which wants both filled
    refined.referenced_objects = [flat]  # faiss's way of keeping the Python object alive
    return refined


def queries_per_second(chunks: list[np.ndarray], search) -> float:
    began = time.perf_counter()
    for chunk in chunks:
        search(chunk)
    return sum(len(chunk) for chunk in chunks) / (time.perf_counter() - began)


def inputs(cache: Path, data: Path, space_name: str):
    """(space, generator, match distance, frames, frame ids, queries, query ids): the distractor generator,
    a real query's distance to its match (distractors.match_distance) and the compact projection fitted on
    the training cities, Gardens Point's day_right frames and its night_right queries,
    each scale's descriptor before any projection, (N, S, D), cached in `cache`."""
    model = load_model()
    rows = Unprojected(model, cache / "unprojected.npz")
    generator, _ = fitted_generator(rows, cache)
    match = match_distance(rows, cache)
    projection = compact_projection(rows, cache) if space_name == "compact" else None
    database, night = read_images(data / "day_right.csv"), read_images(data / "night_right.csv")
    frames = rows.many([r.path for r in database])
    queries = rows.many([r.path for r in night])
    rows.save()
    frame_ids = np.array([int(r.extra["frame"]) for r in database])
    query_ids = np.array([int(r.extra["frame"]) for r in night])
    return Space(space_name, projection), generator, match, frames, frame_ids, queries, query_ids


def compact_projection(rows, cache: Path) -> tuple[np.ndarray, np.ndarray]:
    """The compact model's projection, fitted once and kept in `cache`: a refit on other threads differs in
    the last bits, so it would name another model id and rebuild a 10^7 store that took hours."""
    path = cache / f"compact-d{COMPACT_DIM}-w{COMPACT_WHITEN:g}-{'-'.join(map(str, COMPACT_SEEDS))}.npz"
    if path.exists():
        with np.load(path) as kept:
            return kept["weight"], kept["bias"]
    weight, bias = fit_pca(compact_fit_rows(rows, cache), COMPACT_DIM, COMPACT_WHITEN)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.stem + ".partial.npz")  # renamed whole: a killed run leaves no half file
    np.savez(partial, weight=weight, bias=bias)
    partial.replace(path)
    return weight, bias


def compact_fit_rows(rows, cache: Path) -> np.ndarray:
    """What `vpr compact` fits its projection on (vpr.training.compact.fit_compact): every scale's row of the
    training cities' crops and queries, (N·S, D). `rows` is bench_projection.Unprojected."""
    training = training_cities(cache / "training", COMPACT_SEEDS)
    fit = rows.many([r.path for r in training.gallery + training.queries])
    return fit.reshape(-1, fit.shape[2])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10000,100000,1000000")
    parser.add_argument("--country", action="store_true", help=f"Add the {COUNTRY_SIZE:,} point.")
    parser.add_argument("--space", choices=("served", "compact"), default="compact")
    parser.add_argument("--index", default="ivf-pq")
    parser.add_argument("--cache", type=Path, default=Path("var/bench/projection"))
    parser.add_argument("--out", type=Path, default=Path("var/bench/scale"))
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument(
        "--inputs-only",
        action="store_true",
        help="Render and embed what the scale benchmarks share into --cache, and stop (bench/run_all.py's first step).",
    )
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    faiss.omp_set_num_threads(1)
    began = time.monotonic()
    space, *rest = inputs(args.cache, args.data, args.space)
    if args.inputs_only:
        print(f"inputs ready in {args.cache} ({time.monotonic() - began:.0f} s)")
        return
    sizes = [int(size) for size in args.sizes.split(",")] + ([COUNTRY_SIZE] if args.country else [])
    report = []
    for size in sizes:  # the JSON after every size: the 10^7 point comes last and takes the longest
        report.append(measure(size, args, space, *rest))
        (args.out / f"scale-{space.name}.json").write_text(
            json.dumps({"date": time.strftime("%Y-%m-%d"), "space": space.name, "sizes": report}, indent=1)
        )
    summary(report)
    plot(report, args.out / f"scale-{space.name}.png")


def summary(report: list[dict]) -> None:
    """Per preset and size: p50 and its ratio to the smallest size's (the curve's growth; the sizes grow
    by 10× a step), 10-recall@10, and R@1 against the full 1280-d brute force over the same rows."""
    base = report[0]
    print(
        f"\n| preset | N | p50 ms | p50 / p50 at {base['size']:,} | 10-R@10 copies | 1-R@1 copies |"
        " 10-R@10 Gardens Point | R@1 | R@1 − brute force 1280-d |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for preset in PRESETS:
        for entry in report:
            row, first = entry["presets"][preset], base["presets"][preset]
            print(
                f"| {preset} | {entry['size']:,} | {row['p50_ms']:.2f} | {row['p50_ms'] / first['p50_ms']:.2f} |"
                f" {row['10_recall@10']:.3f} | {row['1_recall@1']:.3f} | {row['10_recall@10_gardens_point']:.3f} |"
                f" {row['r@1']:.3f} | {row['r@1'] - entry['exact_r@1']:+.3f} |"
            )
    print("\n| N | build s | disk B/crop | anon. RAM B/crop | shard / faiss q/s, bare and re-scoring (preset, batch) |")
    print("|---|---|---|---|---|")
    for entry in report:
        ratios = ", ".join(
            f"{r['shard_qps'] / r['faiss_qps']:.2f}× / "
            + ("–" if "faiss_refined_qps" not in r else f"{r['shard_qps'] / r['faiss_refined_qps']:.2f}×")
            + f" ({r['preset']}, {r['batch']})"
            for r in entry["against_faiss"]
        )
        build = "reused" if entry["build_s"] is None else f"{entry['build_s']:.0f}"
        print(
            f"| {entry['size']:,} | {build} | {entry['disk_bytes_per_crop']:.0f} |"
            f" {entry['anon_rss_bytes_per_crop']:.0f} | {ratios} |"
        )


def plot(report: list[dict], path: Path) -> None:
    """p50 per query descriptor and 10-recall@10 against N, one line per preset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = [entry["size"] for entry in report]
    figure, (latency, recall) = plt.subplots(1, 2, figsize=(11, 4.5))
    for preset in PRESETS:
        rows = [entry["presets"][preset] for entry in report]
        latency.plot(sizes, [r["p50_ms"] for r in rows], "o-", label=f"preset {preset}")
        recall.plot(sizes, [r["10_recall@10"] for r in rows], "o-", label=f"preset {preset}")
    latency.set(xscale="log", yscale="log", xlabel="crops in the city", ylabel="p50 ms per query descriptor")
    recall.set(xscale="log", xlabel="crops in the city", ylabel="10-recall@10 against exact search (copies)")
    for ax in (latency, recall):
        ax.grid(True, which="both", alpha=0.3)
    recall.legend(fontsize=8)
    figure.suptitle(f"one shard process, one thread, {report[0]['space']} space ({report[0]['dim']}-d)")
    figure.tight_layout()
    figure.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
