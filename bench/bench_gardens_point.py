"""Gardens Point Walking through the product's own search path: base descriptor and re-ranked, all pairs.

    .venv/bin/python bench/bench_gardens_point.py [--data ../shared/data/gardens_point] [--out var/bench]
                                                  [--rerank-k 20] [--latency-queries 40] [--ablation]

For each pair (database → queries) it builds the database as a gallery (in a persistent store under
var/, so re-runs reuse the descriptors and the cached gallery local features), evaluates the queries
with and without re-ranking (vpr.rerank, frozen DEFAULT_SETTINGS), and prints one table: R@1/5/10/20 at
25 m (±2 frames), R@1 under the VPR tutorial's exact-frame protocol (only the same frame counts, other
frames within ±8 ignored), per-query latency of a single-image search (global search; re-ranking added),
and the disk the gallery's local features take per image. --ablation adds one row per lever (each
alone) and the chosen combination. The data is read from shared/, never copied into the project.

Settings were chosen on day_left → night_right only and then frozen (see vpr/rerank.py).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import statistics
import time
from pathlib import Path

import torch

from vpr.api import VPR
from vpr.evaluation import first_positive_ranks_by_path
from vpr.images import decode_image

PAIRS = [("day_right", "night_right"), ("day_left", "night_right"), ("day_left", "day_right")]
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gardens_point"
TUNED_ON = "day_left → night_right"


def frames(csv_path: Path) -> dict[str, int]:
    base = csv_path.parent.resolve()
    with open(csv_path, newline="") as handle:
        return {str((base / row["path"]).resolve()): int(row["frame"]) for row in csv.DictReader(handle)}


def exact_frame_r1(report: dict, db_csv: Path, q_csv: Path) -> float:
    """VPR tutorial protocol: positive = the same frame; frames within ±8 (other than it) are ignored."""
    db, qs = frames(db_csv), frames(q_csv)
    by_frame = {f: p for p, f in db.items()}
    positives, ignored = {}, {}
    for q, f in qs.items():
        positives[q] = {by_frame[f]} if f in by_frame else set()
        ignored[q] = {by_frame[g] for g in range(f - 8, f + 9) if g != f and g in by_frame}
    queries = [str(Path(r["query"]).resolve()) for r in report["per_query"]]
    ranked = [[str(Path(p).resolve()) for p in r["ranked"]] for r in report["per_query"]]
    ranks = first_positive_ranks_by_path(queries, ranked, positives, ignored)
    return sum(1 for r in ranks if r == 1) / max(len(ranks), 1)


def latency(api: VPR, q_csv: Path, city: str, count: int, rerank_k: int, with_rerank: bool = True) -> dict:
    """One single-image search (decode excluded), as a user's request runs: global only and re-ranked,
    interleaved query by query so both see the same machine load (the 2 cores are shared). Medians of
    wall-clock ms and of this process's CPU ms (less sensitive to other processes' load)."""
    with open(q_csv, newline="") as handle:
        paths = [str(q_csv.parent / row["path"]) for row in csv.DictReader(handle)]
    step = max(1, len(paths) // count)
    pixels = [decode_image(p).pixels for p in paths[::step][:count]]
    modes = (False, True) if with_rerank else (False,)
    for rerank in modes:  # warm up
        api.search([pixels[0]], k=20, cities=[city], rerank=rerank, rerank_k=rerank_k)
    wall: dict[bool, list[float]] = {False: [], True: []}
    cpu: dict[bool, list[float]] = {False: [], True: []}
    for image in pixels:
        for rerank in modes:
            w, c = time.perf_counter(), time.process_time()
            api.search([image], k=20, cities=[city], rerank=rerank, rerank_k=rerank_k)
            wall[rerank].append(1000 * (time.perf_counter() - w))
            cpu[rerank].append(1000 * (time.process_time() - c))
    med = statistics.median
    if not with_rerank:
        return {"global_ms": med(wall[False]), "global_cpu_ms": med(cpu[False])}
    return {"global_ms": med(wall[False]), "rerank_ms": med(wall[True]),
            "added_ms": med([b - a for a, b in zip(wall[False], wall[True])]),
            "global_cpu_ms": med(cpu[False]), "added_cpu_ms": med([b - a for a, b in zip(cpu[False], cpu[True])])}


def run_pair(api: VPR, data: Path, database: str, queries: str, rerank: bool, rerank_k: int,
             latency_queries: int, city_suffix: str = "") -> dict:
    city = database.replace("_", "-") + city_suffix
    db_csv, q_csv = data / f"{database}.csv", data / f"{queries}.csv"
    api.build(city, db_csv)
    row: dict = {"pair": f"{database} → {queries}"}
    disk = api.prepare_rerank(city) if rerank else None
    report = api.evaluate(q_csv, city=city, radius_m=25.0, k=20, rerank=rerank, rerank_k=rerank_k)
    row.update(report["recall"])
    row["exact_R@1"] = exact_frame_r1(report, db_csv, q_csv)
    row["ap"] = report["ap"]
    timing = latency(api, q_csv, city, latency_queries, rerank_k, rerank) if latency_queries else {}
    row["ms_query"] = timing.get("rerank_ms" if rerank else "global_ms")
    row["added_ms"] = timing.get("added_ms") if rerank else None
    row["cpu_ms_query"] = timing.get("global_cpu_ms")
    row["added_cpu_ms"] = timing.get("added_cpu_ms") if rerank else None
    row["local_kb_per_image"] = disk["bytes_per_image"] / 1024 if disk else 0.0
    row["model_id"] = report["model_id"]
    row["first_positive_rank"] = report["first_positive_rank"]
    return row


def print_table(title: str, rows: list[dict]) -> None:
    print(f"\n{title}")
    print(f"{'database → queries':<27} {'method':<34} {'R@1':>6} {'R@5':>6} {'R@10':>6} {'R@20':>6} {'exact':>6}"
          f" {'AP':>6} {'ms/q':>7} {'+ms':>6} {'+cpu':>6} {'+KB/img':>8}")
    for r in rows:
        ms = f"{r['ms_query']:7.1f}" if r.get("ms_query") is not None else f"{'-':>7}"
        added = f"{r['added_ms']:6.1f}" if r.get("added_ms") is not None else f"{'-':>6}"
        cpu = f"{r['added_cpu_ms']:6.1f}" if r.get("added_cpu_ms") is not None else f"{'-':>6}"
        print(f"{r['pair']:<27} {r['method']:<34} {r['R@1']:>6.3f} {r['R@5']:>6.3f} {r['R@10']:>6.3f} {r['R@20']:>6.3f}"
              f" {r['exact_R@1']:>6.3f} {r['ap']:>6.3f} {ms} {added} {cpu} {r['local_kb_per_image']:>8.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, default=Path("var/bench"))
    parser.add_argument("--store", type=Path, default=Path("var/bench/gardens_point_store"),
                        help="Gallery store (kept: re-runs reuse descriptors and gallery local features).")
    parser.add_argument("--model", default=None)
    parser.add_argument("--rerank-k", type=int, default=20)
    parser.add_argument("--latency-queries", type=int, default=40, help="Single-image searches timed per row.")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the target machine has 2 cores).")
    parser.add_argument("--ablation", action="store_true", help="Also measure each lever alone.")
    parser.add_argument("--pairs", default="all", help="Comma-separated pair indices 0-2 (default all).")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    pairs = PAIRS if args.pairs == "all" else [PAIRS[int(i)] for i in args.pairs.split(",")]
    api = VPR(args.store, model=args.model, progress=False)
    from vpr.rerank import DEFAULT_SETTINGS
    rows = []
    for database, queries in pairs:
        base = run_pair(api, args.data, database, queries, False, args.rerank_k, args.latency_queries)
        base["method"] = "global (Lite0 GeM 320)"
        reranked = run_pair(api, args.data, database, queries, True, args.rerank_k, args.latency_queries)
        reranked["method"] = f"+ re-rank top {args.rerank_k} (chosen)"
        rows += [base, reranked]
    print_table(f"Gardens Point, R@N at 25 m (±2 frames); exact = exact-frame protocol (±8 ignored); "
                f"ms/q = one single-image search (median wall ms, {args.threads} torch threads), +ms = re-ranking added "
                f"(median of interleaved per-query differences), +cpu = the same in process CPU ms; settings chosen "
                f"on {TUNED_ON} only",
                rows)
    print(f"model {rows[0]['model_id']}; re-rank settings {json.dumps(DEFAULT_SETTINGS.to_dict())}")
    ablation = run_ablation(args, pairs) if args.ablation else []
    args.out.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = args.out / f"gardens_point-{stamp}.json"
    out.write_text(json.dumps({"rows": rows, "ablation": ablation, "tuned_on": TUNED_ON,
                               "rerank_settings": DEFAULT_SETTINGS.to_dict()}, indent=2, ensure_ascii=False))
    from vpr.evaluation import plot_recall, recall_curve
    plot = args.out / f"gardens_point-{stamp}-recall.png"
    plot_recall({f"{r['pair']}, {'re-ranked' if 're-rank' in r['method'] else 'global'}":
                 recall_curve(r["first_positive_rank"], 20) for r in rows}, plot, "Gardens Point, 25 m")
    print(f"written {out} and {plot}")


def run_ablation(args, pairs) -> list[dict]:
    """Each lever alone, then the chosen combination; same table columns."""
    from vpr.embedding import ImageEmbedder
    from vpr.models import DEFAULT_MODEL, load_model
    from vpr.multiscale import MultiScaleEmbedder, QueryNormalizingEmbedder
    from vpr.rerank import DEFAULT_SETTINGS, normalize_illumination
    name = args.model or DEFAULT_MODEL
    model = load_model(name)
    gem4 = load_model(name)
    with torch.no_grad():
        gem4.pool.p.fill_(4.0)
    levers = [
        ("global, base", ImageEmbedder(model), None, None),
        ("global, multi-scale 320+640", MultiScaleEmbedder(model, (320, 640)), None, None),
        ("global, input 480 px", ImageEmbedder(load_model(name, input_long_side=480)), None, None),
        ("global, GeM p=4", ImageEmbedder(gem4), None, None),
        ("global, query CLAHE", ImageEmbedder(model), None, "clahe"),
        ("re-rank, homography", ImageEmbedder(model), dataclasses.replace(DEFAULT_SETTINGS, geometry="homography"), None),
        ("re-rank, affine", ImageEmbedder(model), dataclasses.replace(DEFAULT_SETTINGS, geometry="affine"), None),
        ("re-rank, local 640 px (2nd pass)", ImageEmbedder(model), dataclasses.replace(DEFAULT_SETTINGS, long_side=640,
                                                                                    threshold=0.8), None),
        ("re-rank, 128 keypoints", ImageEmbedder(model), dataclasses.replace(DEFAULT_SETTINGS, max_keypoints=128), None),
        ("chosen: re-rank F, 320, all cells", ImageEmbedder(model), DEFAULT_SETTINGS, None),
    ]
    rows = []
    base_ms: dict[str, float] = {}
    for label, embedder, settings, illumination in levers:
        for database, queries in pairs:
            api = VPR(args.store, progress=False, embedder=embedder)
            suffix = "" if embedder.model_id == model.model_id else "-" + label.split(",")[1].strip().split()[0].lower()
            suffix = "".join(c if c.isalnum() or c == "-" else "" for c in suffix.replace(" ", "-"))[:20]
            city = database.replace("_", "-") + suffix
            api.build(city, args.data / f"{database}.csv")
            if illumination:
                api = VPR(args.store, progress=False,
                          embedder=QueryNormalizingEmbedder(embedder, lambda p: normalize_illumination(p, illumination)))
            api.rerank_settings = settings
            row = run_pair(api, args.data, database, queries, settings is not None, args.rerank_k,
                           args.latency_queries, suffix)
            row["method"] = label
            pair = row["pair"]
            if label == "global, base":
                base_ms[pair] = row["ms_query"]
            if settings is None and row["ms_query"] is not None and pair in base_ms:
                row["added_ms"] = row["ms_query"] - base_ms[pair]  # global levers: vs the base run
            row["global_kb_per_image"] = embedder.descriptor_dim * 4 / 1024
            rows.append(row)
            print_table("", [row])
    print_table("Ablation (each lever alone; +ms vs global base; +KB/img = local features on disk)", rows)
    return rows


if __name__ == "__main__":
    main()
