"""The shard beside Milvus Lite (issue 12): the same vectors, the same queries, at equal 10-recall@10.

    .venv/bin/python bench/bench_milvus.py [--sizes 10000,100000[,1000000]] [--milvus-index IVF_FLAT,IVF_SQ8,FLAT]
                                           [--nprobes 1,2,...,256] [--repeats 2] [--batch1-queries N]
                                           [--cache var/bench/projection] [--out var/bench/scale]
                                           [--report var/bench/milvus]

The city and the queries are bench/bench_scale.py's, built by its own code: Gardens Point's day_right
frames among N − 200 of bench/distractors.py's distractors, its 200 copies of distractors as queries (the
night_right frames find Gardens Point frames, which no distractor resembles, so every setting of either
system found all their neighbours), its descriptor space (`--space`: the compact 768-d model's by
default, or the served 1280-d one), and its store (`--out`; a store of the same size and space is
reused). The shard side
is GalleryVersion.search at each precision preset. The Milvus Lite side (`pip install .[bench]`) gets
the same rows in the same order (id = the shard's position), streamed chunk by chunk from the generator
into one collection, with each index type in turn and a sweep of its nprobe. Milvus Lite 3.x is pure
Python: its gRPC server runs in a thread of this process and builds one faiss index per segment. It
has FLAT (brute force), IVF_FLAT, IVF_SQ8, HNSW and HNSW_SQ. Its IVF_PQ raises NotImplementedError, so the
shard's IVF-PQ has no twin; the IVF types are the closest. Both sides: k = 10, one faiss thread,
queries one at a time (batch 1) and 16 at a time (queries/s: the best of two passes, one for FLAT),
10-recall@10 against the same exact search. Memory is the anonymous RSS that opening adds: the store's for the shard,
and for Milvus Lite what opening the collection, loading its index and one search add to a fresh process,
plus any child process's (it starts none); what the insert left in this process is reported beside it.
At each shard preset, the Milvus setting within ±0.01 of its recall that answers fastest (batch 1 and 16
each), and the shard / Milvus ratio of queries per second. A preset can overshoot every Milvus setting
near its recall (a small city's lists probed almost all), so a second table asks it the other way, as
ANN benchmarks do: at each recall target, each system's fastest setting that reaches it, and the ratio.
Milvus Lite answers about 1 query/s one at a time at 10^6 crops: `--nprobes` and `--repeats` trim its sweep,
and `--batch1-queries` times its batch 1 on the first queries only (its recall is always over them all).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_gardens_point import DEFAULT_DATA  # noqa: E402
from bench_scale import (  # noqa: E402
    PRESETS,
    anonymous_rss,
    distractor_copies,
    exact_search,
    inputs,
    scale_store,
    stored_chunks,
)

from vpr.gallery.index import NPROBE_BY_PRECISION, RESCORE_BY_PRECISION  # noqa: E402

K = 10
BATCH = 16
INSERT_ROWS = 4096  # rows per insert call: 21 MB of 1280-d float32
COLLECTION = "scale"
RECALL_TOLERANCE = 0.01
RECALL_TARGETS = (0.90, 0.95, 0.98, 0.99)
REPEATS = 2
NPROBES = (1, 2, 4, 8, 16, 32, 64, 128, 256)


def children_anonymous_rss() -> tuple[int, int]:
    """(anonymous RSS, count) of this process's child processes (Milvus Lite 2.x ran its server as one)."""
    total, count = 0, 0
    for task in Path("/proc/self/task").iterdir():
        for pid in (task / "children").read_text().split():
            try:
                total += anonymous_rss(pid)
                count += 1
            except FileNotFoundError:
                pass
    return total, count


def loaded_memory(path: Path) -> dict:
    """What opening the collection, loading its index and one search add to a fresh process (`--probe`),
    as store.open is measured for the shard: this process's heap still holds what the insert left."""
    answer = subprocess.run(
        [sys.executable, __file__, "--probe", str(path)], check=True, capture_output=True, text=True
    ).stdout
    return json.loads(answer.strip().splitlines()[-1])


def probe(path: Path) -> None:
    from pymilvus import MilvusClient

    faiss.omp_set_num_threads(1)
    before = anonymous_rss()
    client = MilvusClient(str(path))
    client.load_collection(COLLECTION)
    dim = next(f for f in client.describe_collection(COLLECTION)["fields"] if f["name"] == "vec")["params"]["dim"]
    query = np.full((1, int(dim)), 1 / np.sqrt(int(dim)), np.float32)
    client.search(COLLECTION, data=query.tolist(), limit=K, output_fields=["id"])
    drain(path)
    anon = anonymous_rss() - before
    children, count = children_anonymous_rss()
    print(json.dumps({"anon": anon, "children": children, "child_count": count}))


def release(path: Path) -> None:
    """Stops the Milvus Lite server of `path` in this process, which frees its data folder's lock."""
    from milvus_lite.server_manager import server_manager_instance

    server_manager_instance.release_server(str(path.resolve()))


def recall(found: list[list[int]], exact: np.ndarray) -> float:
    return float(np.mean([len(set(f) & set(e.tolist())) / K for f, e in zip(found, exact)]))


def timed(search, queries: np.ndarray, batch: int, repeats: int = REPEATS) -> tuple[float, list[list[int]]]:
    """Queries per second of `search` over `queries` in batches of `batch` (a last short batch dropped), the
    best of `repeats` passes (the machine is shared), and the ids the first pass found."""
    chunks = [queries[i : i + batch] for i in range(0, len(queries) - batch + 1, batch)]
    best, first = 0.0, None
    for _ in range(repeats):
        found = []
        began = time.perf_counter()
        for chunk in chunks:
            found.extend(search(chunk))
        best = max(best, sum(len(c) for c in chunks) / (time.perf_counter() - began))
        first = found if first is None else first
    return best, first


def shard_side(size: int, args, space, generator, frames, queries, exact_p) -> dict:
    store, build_s = scale_store(size, args.out, args.index, generator, frames, space)
    before = anonymous_rss()
    gallery = store.open("scale")
    added = anonymous_rss() - before
    rows = []
    for preset in PRESETS:

        def search(chunk, preset=preset):
            return [[p for _, p in hits] for hits in gallery.search(chunk, K, space.model_id, precision=preset)]

        timed(search, queries[:BATCH], 1, 1)  # warm
        qps1, found = timed(search, queries, 1)
        qps16, _ = timed(search, queries, BATCH)
        rows.append(
            {
                "system": "shard",
                "settings": f"{gallery.index_type} preset {preset} (nprobe {NPROBE_BY_PRECISION[preset]}, "
                f"{RESCORE_BY_PRECISION[preset]}×k re-scored)",
                "preset": preset,
                "10_recall@10": recall(found, exact_p),
                "qps_batch1": qps1,
                "qps_batch16": qps16,
            }
        )
        print_row(size, rows[-1], added / size)
    return {"build_s": build_s, "anon_rss_bytes_per_crop": added / size, "rows": rows, "gallery": gallery}


def milvus_side(size: int, args, space, generator, frames, queries, exact_p, index_type: str) -> dict:
    from pymilvus import DataType, MilvusClient

    path = args.report / f"milvus-{space.name}-{size}.db"
    before = anonymous_rss()
    started = time.monotonic()
    client = MilvusClient(str(path))
    reused = client.has_collection(COLLECTION) and client.get_collection_stats(COLLECTION)["row_count"] == size
    if not reused:  # else a rerun reuses the rows, and only the index is built again
        if client.has_collection(COLLECTION):
            client.drop_collection(COLLECTION)
        schema = client.create_schema(auto_id=False)
        schema.add_field("id", DataType.INT64, is_primary=True)
        schema.add_field("vec", DataType.FLOAT_VECTOR, dim=queries.shape[1])
        client.create_collection(COLLECTION, schema=schema)
        start = 0
        for rows in stored_chunks(generator, size - len(frames), frames, space):
            for i in range(0, len(rows), INSERT_ROWS):
                part = rows[i : i + INSERT_ROWS]
                client.insert(COLLECTION, [{"id": start + j, "vec": v} for j, v in enumerate(part)])
                start += len(part)
        client.flush(COLLECTION)
    insert_s = time.monotonic() - started
    drain(path)
    client.release_collection(COLLECTION)
    for name in client.list_indexes(COLLECTION):
        client.drop_index(COLLECTION, name)
    nlist = max(1, min(int(4 * np.sqrt(size)), size // 39))  # the shard's rule (vpr/gallery/index.py)
    params = client.prepare_index_params()
    build = {} if index_type == "FLAT" else {"nlist": nlist}
    params.add_index("vec", index_type=index_type, metric_type="L2", params=build)
    started = time.monotonic()
    client.create_index(COLLECTION, params)
    client.load_collection(COLLECTION)
    drain(path)
    index_s = time.monotonic() - started
    segments = segment_rows(path)
    built = anonymous_rss() - before  # with what the insert left behind: see loaded_memory
    rows = []
    for nprobe in (None,) if index_type == "FLAT" else [n for n in args.nprobes if n <= nlist]:
        search_params = {"metric_type": "L2", "params": {} if nprobe is None else {"nprobe": nprobe}}

        def search(chunk, search_params=search_params):
            answer = client.search(  # only the ids back: Milvus Lite returns every field unless told
                COLLECTION, data=chunk.tolist(), limit=K, output_fields=["id"], search_params=search_params
            )
            return [[int(hit["id"]) for hit in hits] for hits in answer]

        timed(search, queries[:BATCH], 1, 1)  # warm
        repeats = 1 if nprobe is None else args.repeats  # FLAT's pass takes minutes at 10^5
        qps16, _ = timed(search, queries, BATCH, repeats)
        found = [ids for start in range(0, len(queries), BATCH) for ids in search(queries[start : start + BATCH])]
        qps1, _ = timed(search, queries[: args.batch1_queries], 1, repeats)
        settings = index_type if nprobe is None else f"{index_type} nlist {nlist} nprobe {nprobe}"
        rows.append(
            {
                "system": "milvus-lite",
                "settings": settings,
                "index_type": index_type,
                "nprobe": nprobe,
                "10_recall@10": recall(found, exact_p),
                "qps_batch1": qps1,
                "qps_batch16": qps16,
            }
        )
        print_row(size, rows[-1], None)
    client.close()
    release(path)
    loaded = loaded_memory(path)
    print(
        f"{size:>9} milvus-lite {index_type}: {'reused rows' if reused else f'inserted in {insert_s:.1f} s'}, "
        f"index and load {index_s:.1f} s, segments of {segments} rows; {built / size:.0f} B/crop of anonymous "
        f"memory added by {'load' if reused else 'insert'}, index and search here; opened afresh in another "
        f"process, {loaded['anon'] / size:.0f} B/crop there and {loaded['children'] / size:.0f} B/crop in its "
        f"{loaded['child_count']} child processes",
        flush=True,
    )
    return {
        "index_type": index_type,
        "nlist": None if index_type == "FLAT" else nlist,
        "insert_s": None if reused else insert_s,
        "index_and_load_s": index_s,
        "segment_rows": segments,
        "build_anon_rss_bytes_per_crop": built / size,
        "anon_rss_bytes_per_crop": loaded["anon"] / size,
        "children_anon_rss_bytes_per_crop": loaded["children"] / size,
        "child_processes": loaded["child_count"],
        "rows": rows,
    }


def server_collection(path: Path):
    """The collection object inside the Milvus Lite server this process runs (3.x runs it in a thread)."""
    from milvus_lite.server_manager import server_manager_instance

    _, db, _ = server_manager_instance._servers[str(path.resolve())]
    return db.get_collection(COLLECTION)


def drain(path: Path) -> None:
    """Waits for Milvus Lite's background compaction and index builds, so that the search sees settled segments."""
    server_collection(path)._wait_for_bg()


def segment_rows(path: Path) -> list[int]:
    return sorted(segment.num_rows for segment in server_collection(path)._segment_cache.values())


def print_row(size: int, row: dict, memory_per_crop: float | None) -> None:
    memory = "" if memory_per_crop is None else f"  {memory_per_crop:7.0f} B/crop"
    print(
        f"{size:>9} {row['system']:<11} {row['settings']:<50} 10-R@10 {row['10_recall@10']:.3f}  "
        f"{row['qps_batch1']:8.1f} q/s batch 1  {row['qps_batch16']:8.1f} q/s batch {BATCH}{memory}",
        flush=True,
    )


def matches(shard_rows: list[dict], milvus_rows: list[dict]) -> list[dict]:
    """Per shard preset, the fastest Milvus Lite setting (batch 1) within ±RECALL_TOLERANCE of its recall."""
    out = []
    for shard in shard_rows:
        near = [m for m in milvus_rows if abs(m["10_recall@10"] - shard["10_recall@10"]) <= RECALL_TOLERANCE]
        if not near:
            continue
        row = {"preset": shard["preset"], "shard_recall": shard["10_recall@10"]}
        for key in ("batch1", f"batch{BATCH}"):
            best = max(near, key=lambda m: m[f"qps_{key}"])
            row[f"milvus_{key}"] = best["settings"]
            row[f"milvus_recall_{key}"] = best["10_recall@10"]
            row[f"ratio_{key}"] = shard[f"qps_{key}"] / best[f"qps_{key}"]
        out.append(row)
    return out


def at_targets(shard_rows: list[dict], milvus_rows: list[dict]) -> list[dict]:
    """Per recall target and batch size, each system's fastest setting reaching the target, and the ratio."""
    out = []
    for target in RECALL_TARGETS:
        for key in ("batch1", f"batch{BATCH}"):
            row = {"target": target, "batch": key}
            for name, rows in (("shard", shard_rows), ("milvus", milvus_rows)):
                reaching = [r for r in rows if r["10_recall@10"] >= target]
                best = max(reaching, key=lambda r: r[f"qps_{key}"]) if reaching else None
                row[name] = None if best is None else {k: best[k] for k in ("settings", "10_recall@10", f"qps_{key}")}
            if row["shard"] and row["milvus"]:
                row["ratio"] = row["shard"][f"qps_{key}"] / row["milvus"][f"qps_{key}"]
            out.append(row)
    return out


def measure(size: int, args, space, generator, match, frames) -> dict:
    """The queries are bench_scale's copies of this size's distractors; the exact search is in the stored space."""
    distractors = size - len(frames)
    queries = distractor_copies(generator, match, size, distractors)
    exact_p = exact_search(generator, distractors, frames, queries, space, K)["stored"]
    queries = space.stored(queries)
    shard = shard_side(size, args, space, generator, frames, queries, exact_p)
    del shard["gallery"]
    milvus = [
        milvus_side(size, args, space, generator, frames, queries, exact_p, t) for t in args.milvus_index.split(",")
    ]
    milvus_rows = [row for m in milvus for row in m["rows"]]
    equal = matches(shard["rows"], milvus_rows)
    for row in equal:
        print(
            f"{size:>9} equal recall: shard preset {row['preset']} ({row['shard_recall']:.3f}): shard/Milvus q/s "
            f"{row['ratio_batch1']:.2f}× batch 1 against {row['milvus_batch1']} ({row['milvus_recall_batch1']:.3f}), "
            f"{row[f'ratio_batch{BATCH}']:.2f}× batch {BATCH} against {row[f'milvus_batch{BATCH}']} "
            f"({row[f'milvus_recall_batch{BATCH}']:.3f})",
            flush=True,
        )
    return {
        "size": size,
        "shard": shard,
        "milvus": milvus,
        "equal_recall": equal,
        "targets": at_targets(shard["rows"], milvus_rows),
    }


def plot(report: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    for ax, key, batch in zip(axes, ("qps_batch1", "qps_batch16"), (1, BATCH)):
        for entry in report:
            ax.plot(
                [r["10_recall@10"] for r in entry["shard"]["rows"]],
                [r[key] for r in entry["shard"]["rows"]],
                "o-",
                label=f"shard IVF-PQ, N={entry['size']:,}",
            )
            for milvus in entry["milvus"]:
                ax.plot(
                    [r["10_recall@10"] for r in milvus["rows"]],
                    [r[key] for r in milvus["rows"]],
                    "s--",
                    label=f"Milvus Lite {milvus['index_type']}, N={entry['size']:,}",
                )
        ax.set(xlabel="10-recall@10", title=f"batch {batch}, one thread", yscale="log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("queries / s")
    axes[1].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10000,100000")
    parser.add_argument("--index", default="ivf-pq", help="the shard's index type")
    parser.add_argument("--space", choices=("served", "compact"), default="compact")
    parser.add_argument("--milvus-index", default="IVF_FLAT,IVF_SQ8,FLAT", help="Milvus Lite's, comma-separated")
    parser.add_argument("--nprobes", default=",".join(map(str, NPROBES)), help="Milvus Lite's nprobe sweep")
    parser.add_argument("--repeats", type=int, default=REPEATS, help="timed passes per Milvus Lite setting")
    parser.add_argument("--batch1-queries", type=int, default=None, help="Milvus Lite's batch 1 timed on these first")
    parser.add_argument("--cache", type=Path, default=Path("var/bench/projection"))
    parser.add_argument("--out", type=Path, default=Path("var/bench/scale"), help="bench_scale.py's store folder")
    parser.add_argument("--report", type=Path, default=Path("var/bench/milvus"))
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--probe", type=Path, help=argparse.SUPPRESS)  # loaded_memory's fresh process
    args = parser.parse_args()
    args.nprobes = [int(n) for n in args.nprobes.split(",")]
    if args.probe:
        return probe(args.probe)
    args.out.mkdir(parents=True, exist_ok=True)
    args.report.mkdir(parents=True, exist_ok=True)
    faiss.omp_set_num_threads(1)
    space, generator, match, frames, _, _, _ = inputs(args.cache, args.data, args.space)
    report = [measure(int(size), args, space, generator, match, frames) for size in args.sizes.split(",")]
    table(report)
    (args.report / "milvus.json").write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "sizes": report}, indent=1))
    plot(report, args.report / "milvus.png")


def table(report: list[dict]) -> None:
    print(f"\n| size | system | settings | 10-R@10 | q/s batch 1 | q/s batch {BATCH} | memory / crop |")
    print("|---|---|---|---|---|---|---|")
    for entry in report:
        shard = entry["shard"]
        for row in shard["rows"]:
            print(
                f"| {entry['size']:,} | shard | {row['settings']} | {row['10_recall@10']:.3f} | "
                f"{row['qps_batch1']:.0f} | {row['qps_batch16']:.0f} | {shard['anon_rss_bytes_per_crop']:.0f} B |"
            )
        for milvus in entry["milvus"]:
            memory = milvus["anon_rss_bytes_per_crop"] + milvus["children_anon_rss_bytes_per_crop"]
            for row in milvus["rows"]:
                print(
                    f"| {entry['size']:,} | Milvus Lite | {row['settings']} | {row['10_recall@10']:.3f} | "
                    f"{row['qps_batch1']:.0f} | {row['qps_batch16']:.0f} | {memory:.0f} B |"
                )
    print(
        f"\n| size | shard preset (10-R@10) | fastest Milvus Lite within ±{RECALL_TOLERANCE}, batch 1 (10-R@10) "
        f"| shard/Milvus q/s batch 1 | fastest, batch {BATCH} (10-R@10) | shard/Milvus q/s batch {BATCH} |"
    )
    print("|---|---|---|---|---|---|")
    for entry in report:
        for row in entry["equal_recall"]:
            print(
                f"| {entry['size']:,} | {row['preset']} ({row['shard_recall']:.3f}) | {row['milvus_batch1']} "
                f"({row['milvus_recall_batch1']:.3f}) | {row['ratio_batch1']:.2f}× | {row[f'milvus_batch{BATCH}']} "
                f"({row[f'milvus_recall_batch{BATCH}']:.3f}) | {row[f'ratio_batch{BATCH}']:.2f}× |"
            )
        matched = {row["preset"] for row in entry["equal_recall"]}
        for row in entry["shard"]["rows"]:
            if row["preset"] not in matched:
                print(
                    f"| {entry['size']:,} | {row['preset']} ({row['10_recall@10']:.3f}) | none within ±{RECALL_TOLERANCE} | | | |"
                )
    print("\n| size | 10-R@10 at least | batch | shard's fastest | Milvus Lite's fastest | shard/Milvus q/s |")
    print("|---|---|---|---|---|---|")
    for entry in report:
        for row in entry["targets"]:
            key = f"qps_{row['batch']}"
            sides = [
                "none reaches it"
                if side is None
                else f"{side['settings']} ({side['10_recall@10']:.3f}): {side[key]:.0f} q/s"
                for side in (row["shard"], row["milvus"])
            ]
            ratio = f"{row['ratio']:.2f}×" if "ratio" in row else "–"
            print(
                f"| {entry['size']:,} | {row['target']:.2f} | {row['batch'][5:]} | {sides[0]} | {sides[1]} | {ratio} |"
            )


if __name__ == "__main__":
    main()
