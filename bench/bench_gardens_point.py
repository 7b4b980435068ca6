"""Gardens Point Walking through the product's own search path: base descriptor and re-ranked, all pairs.

    .venv/bin/python bench/bench_gardens_point.py [--data ../shared/data/gardens_point] [--out var/bench]
                                                  [--rerank-k 20] [--latency-queries 40] [--ablation]
                                                  [--ablation-only] [--pairs 1]

For each pair (database → queries) it builds the database as a gallery (in a persistent store under
var/, so re-runs reuse the descriptors and the cached gallery local features) and evaluates the queries
four ways: the single-scale global 320 descriptor (the issue's base); that plus re-ranking of the top 20
(vpr.rerank.SINGLE_SCALE_SETTINGS: local features at 512 px, a second partial pass); the multi-scale global
descriptor (vpr.multiscale.DEFAULT_LONG_SIDES, 320+512); and that plus re-ranking, which is what the
cluster serves by default (MULTI_SCALE_SETTINGS, local features at 512 and 320 px out of the descriptor's
own passes). One table: R@1/5/10/20 at 25 m (±2 frames), R@1 under the VPR
tutorial's exact-frame protocol (only the same frame counts, other frames within ±8 ignored), per-query
latency of a single-image search and what each adds over the global 320 search (interleaved), and the
disk the gallery's local features take per image. Every row's forward passes (queries and galleries) run
in ONNX Runtime, the engine the embedders serve (vpr.forward; --engine torch for eager torch); the
gallery's local features are extracted once and cached. --ablation adds one row per lever (each alone on its
baseline) and the chosen combination. The data is read from shared/, never copied into the project.

Settings were chosen on day_left → night_right only and then frozen (see vpr/rerank/settings.py,
vpr/multiscale.py, and bench/tune_rerank_gp.py for the sweep).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import statistics
import time
from pathlib import Path

import numpy as np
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


def latency(runs: list[tuple[VPR, str, bool]], q_csv: Path, count: int, rerank_k: int) -> list[dict]:
    """One single-image search (decode excluded) per run (api, city, rerank), as a user's request runs,
    interleaved query by query so all runs see the same machine load (the 2 cores are shared). Per run:
    medians of wall-clock ms and of this process's CPU ms (less sensitive to other processes' load), and
    the median of the per-query differences to runs[0] (the global-only base)."""
    with open(q_csv, newline="") as handle:
        paths = [str(q_csv.parent / row["path"]) for row in csv.DictReader(handle)]
    step = max(1, len(paths) // count)
    pixels = [decode_image(p).pixels for p in paths[::step][:count]]
    for api, city, rerank in runs:  # warm up
        api.search([pixels[0]], k=20, cities=[city], rerank=rerank, rerank_k=rerank_k)
    wall = [[] for _ in runs]
    cpu = [[] for _ in runs]
    for image in pixels:
        for i, (api, city, rerank) in enumerate(runs):
            w, c = time.perf_counter(), time.process_time()
            api.search([image], k=20, cities=[city], rerank=rerank, rerank_k=rerank_k)
            wall[i].append(1000 * (time.perf_counter() - w))
            cpu[i].append(1000 * (time.process_time() - c))
    med = statistics.median
    return [
        {
            "ms": med(wall[i]),
            "cpu_ms": med(cpu[i]),
            "added_ms": med([b - a for a, b in zip(wall[0], wall[i])]) if i else None,
            "added_cpu_ms": med([b - a for a, b in zip(cpu[0], cpu[i])]) if i else None,
        }
        for i in range(len(runs))
    ]


class QueryNormalizingEmbedder:
    """An embedder whose every image goes through `normalize` first (the queries of the CLAHE lever; the
    gallery keeps the wrapped embedder's descriptors, so the model id stays the same)."""

    def __init__(self, embedder, normalize):
        self.embedder, self.normalize = embedder, normalize
        self.model_id, self.descriptor_dim, self.long_sides = (
            embedder.model_id,
            embedder.descriptor_dim,
            embedder.long_sides,
        )

    @property
    def images_embedded(self) -> int:
        return self.embedder.images_embedded

    def embed_pixels(self, images, progress=None):
        return self.embedder.embed_pixels([self.normalize(image) for image in images], progress)

    def embed_files(self, paths, progress=None):  # one image a pass, as this lever was measured
        return np.concatenate([self.embed_pixels([decode_image(p).pixels], progress) for p in paths])


def city_for(database: str, embedder, base_model_id: str) -> str:
    """One gallery per (database, descriptor): the base model's under the database's name, others under
    a suffix from their model id (e.g. day-right-ms320-512), so descriptors never mix."""
    city = database.replace("_", "-")
    if embedder.model_id == base_model_id:
        return city
    tail = (
        embedder.model_id[len(base_model_id) :]
        if embedder.model_id.startswith(base_model_id)
        else embedder.model_id.split("-")[-1][:8]
    )
    return (city + "-" + "".join(c if c.isalnum() else "-" for c in tail.replace("+", "-")).strip("-"))[:64]


def run_pair(api: VPR, data: Path, database: str, queries: str, city: str, rerank: bool, rerank_k: int) -> dict:
    """Build the database as gallery `city` (reused when unchanged) and evaluate the queries."""
    db_csv, q_csv = data / f"{database}.csv", data / f"{queries}.csv"
    api.build(city, db_csv)
    row: dict = {"pair": f"{database} → {queries}", "city": city}
    disk = api.prepare_rerank(city) if rerank else None
    report = api.evaluate(q_csv, city=city, radius_m=25.0, k=20, rerank=rerank, rerank_k=rerank_k)
    row.update(report["recall"])
    row["exact_R@1"] = exact_frame_r1(report, db_csv, q_csv)
    row["ap"] = report["ap"]
    row["local_kb_per_image"] = disk["bytes_per_image"] / 1024 if disk else 0.0
    row["model_id"] = report["model_id"]
    row["first_positive_rank"] = report["first_positive_rank"]
    return row


def add_latency(rows: list[dict], runs: list[tuple[VPR, str, bool]], q_csv: Path, count: int, rerank_k: int) -> None:
    """Interleaved latency of runs (runs[0] = the global-only base) into rows (one per run)."""
    if not count:
        return
    for row, t in zip(rows, latency(runs, q_csv, count, rerank_k)):
        row["ms_query"], row["added_ms"], row["added_cpu_ms"] = t["ms"], t["added_ms"], t["added_cpu_ms"]


def print_table(title: str, rows: list[dict]) -> None:
    print(f"\n{title}")
    print(
        f"{'database → queries':<27} {'method':<34} {'R@1':>6} {'R@5':>6} {'R@10':>6} {'R@20':>6} {'exact':>6}"
        f" {'AP':>6} {'ms/q':>7} {'+ms':>6} {'+cpu':>6} {'+KB/img':>8}"
    )
    for r in rows:
        ms = f"{r['ms_query']:7.1f}" if r.get("ms_query") is not None else f"{'-':>7}"
        added = f"{r['added_ms']:6.1f}" if r.get("added_ms") is not None else f"{'-':>6}"
        cpu = f"{r['added_cpu_ms']:6.1f}" if r.get("added_cpu_ms") is not None else f"{'-':>6}"
        print(
            f"{r['pair']:<27} {r['method']:<34} {r['R@1']:>6.3f} {r['R@5']:>6.3f} {r['R@10']:>6.3f} {r['R@20']:>6.3f}"
            f" {r['exact_R@1']:>6.3f} {r['ap']:>6.3f} {ms} {added} {cpu} {r['local_kb_per_image']:>8.1f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, default=Path("var/bench"))
    parser.add_argument(
        "--store",
        type=Path,
        default=Path("var/bench/gardens_point_store"),
        help="Gallery store (kept: re-runs reuse descriptors and gallery local features).",
    )
    parser.add_argument("--model", default=None)
    parser.add_argument("--rerank-k", type=int, default=20)
    parser.add_argument("--latency-queries", type=int, default=40, help="Single-image searches timed per row.")
    parser.add_argument("--ablation-latency-queries", type=int, default=20, help="The same, for ablation rows.")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the target machine has 2 cores).")
    parser.add_argument(
        "--engine",
        default="onnxruntime",
        choices=("onnxruntime", "torch"),
        help="Forward passes of queries and galleries (the embedders serve onnxruntime).",
    )
    parser.add_argument("--ablation", action="store_true", help="Also measure each lever alone.")
    parser.add_argument("--ablation-only", action="store_true", help="Only the ablation table.")
    parser.add_argument("--pairs", default="all", help="Comma-separated pair indices 0-2 (default all).")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    pairs = PAIRS if args.pairs == "all" else [PAIRS[int(i)] for i in args.pairs.split(",")]
    from vpr.embedding import Embedder
    from vpr.forward import build_forward
    from vpr.models import DEFAULT_MODEL, load_model
    from vpr.multiscale import DEFAULT_LONG_SIDES
    from vpr.rerank import MULTI_SCALE_SETTINGS, SINGLE_SCALE_SETTINGS

    model = load_model(args.model or DEFAULT_MODEL)
    forward = build_forward(args.engine, model, threads=args.threads, cache_dir=args.store / ".onnx-cache")
    args.forward = forward
    single = Embedder(model, (model.input_long_side,), forward)  # the model's own descriptor
    multi = Embedder(model, DEFAULT_LONG_SIDES, forward)
    scales = "+".join(map(str, DEFAULT_LONG_SIDES))
    rows = []
    for database, queries in [] if args.ablation_only else pairs:
        base_api = VPR(args.store, progress=False, embedder=single)
        ms_api = VPR(args.store, progress=False, embedder=multi)  # re-ranks with settings_for(320+512)
        base_city, ms_city = city_for(database, single, model.model_id), city_for(database, multi, model.model_id)
        base = run_pair(base_api, args.data, database, queries, base_city, False, args.rerank_k)
        base["method"] = "global (Lite0 GeM 320)"
        single_rr = run_pair(base_api, args.data, database, queries, base_city, True, args.rerank_k)
        single_rr["method"] = f"global 320 + re-rank top {args.rerank_k}"
        ms = run_pair(ms_api, args.data, database, queries, ms_city, False, args.rerank_k)
        ms["method"] = f"global multi-scale {scales}"
        served = run_pair(ms_api, args.data, database, queries, ms_city, True, args.rerank_k)
        served["method"] = f"ms {scales} + re-rank {args.rerank_k} (served)"  # local features 512 + 320
        add_latency(
            [base, single_rr, ms, served],
            [
                (base_api, base_city, False),
                (base_api, base_city, True),
                (ms_api, ms_city, False),
                (ms_api, ms_city, True),
            ],
            args.data / f"{queries}.csv",
            args.latency_queries,
            args.rerank_k,
        )
        rows += [base, single_rr, ms, served]
    if rows:
        print_table(
            f"Gardens Point, R@N at 25 m (±2 frames); exact = exact-frame protocol (±8 ignored); "
            f"ms/q = one single-image search (median wall ms, {args.engine}, {args.threads} threads), +ms = added "
            f"vs the global 320 search (median of interleaved per-query differences), +cpu = the same in "
            f"process CPU ms; +KB/img = gallery local features on disk (the global descriptor is "
            f"{model.descriptor_dim * 4 / 1024:.0f} KB/img in every row); settings chosen on {TUNED_ON} only",
            rows,
        )
        print(
            f"model {rows[0]['model_id']}; multi-scale {scales}; re-rank settings served (multi-scale) "
            f"{json.dumps(MULTI_SCALE_SETTINGS.to_dict())}; single-scale {json.dumps(SINGLE_SCALE_SETTINGS.to_dict())}"
        )
    ablation = run_ablation(args, pairs, model) if (args.ablation or args.ablation_only) else []
    args.out.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = args.out / f"gardens_point-{stamp}.json"
    out.write_text(
        json.dumps(
            {
                "rows": rows,
                "ablation": ablation,
                "tuned_on": TUNED_ON,
                "multi_scale": list(DEFAULT_LONG_SIDES),
                "engine": args.engine,
                "rerank_settings": MULTI_SCALE_SETTINGS.to_dict(),
                "single_scale_rerank_settings": SINGLE_SCALE_SETTINGS.to_dict(),
            },
            indent=2,
            ensure_ascii=False,
        )
    )
    written = [str(out)]
    if rows:
        from vpr.evaluation import plot_recall, recall_curve

        plot = args.out / f"gardens_point-{stamp}-recall.png"
        plot_recall(
            {f"{r['pair']}, {r['method']}": recall_curve(r["first_positive_rank"], 20) for r in rows},
            plot,
            "Gardens Point, 25 m",
        )
        written.append(str(plot))
    print(f"written {' and '.join(written)}")


def run_ablation(args, pairs, model) -> list[dict]:
    """Each lever alone on top of its baseline (global levers on the global 320 search, re-ranking levers
    on the previous re-ranking settings), then the chosen combination. +ms: added per query vs the global
    320 search, interleaved in the same loop (second passes included); +KB/img: gallery local features."""
    from vpr.embedding import Embedder
    from vpr.forward import build_forward
    from vpr.models import DEFAULT_MODEL, load_model
    from vpr.multiscale import DEFAULT_LONG_SIDES
    from vpr.rerank import MULTI_SCALE_SETTINGS, PREVIOUS_SETTINGS, SINGLE_SCALE_SETTINGS, normalize_illumination

    gem4 = load_model(args.model or DEFAULT_MODEL)
    with torch.no_grad():
        gem4.pool.p.fill_(4.0)
    single = Embedder(model, (model.input_long_side,), args.forward)
    multi = Embedder(model, DEFAULT_LONG_SIDES, args.forward)
    scales = "+".join(map(str, DEFAULT_LONG_SIDES))
    P, R = PREVIOUS_SETTINGS, dataclasses.replace
    levers = [  # label, embedder (gallery and queries), re-rank settings or None, query-only normalisation
        ("global 320, base", single, None, None),
        (f"global multi-scale {scales}", multi, None, None),
        ("global multi-scale 320+640", Embedder(model, (320, 640), args.forward), None, None),
        (
            "global GeM p=4",
            Embedder(
                gem4,
                (320,),
                build_forward(args.engine, gem4, threads=args.threads, cache_dir=args.store / ".onnx-cache"),
            ),
            None,
            None,
        ),
        ("global, query CLAHE", single, None, "clahe"),
        ("re-rank previous (320 F 0.4)", single, P, None),
        ("  + centred descriptors", single, R(P, transform="center"), None),
        ("  + local 512 px, 0.7 (2nd pass)", single, R(P, long_side=512, threshold=0.7), None),
        ("  + homography 0.6", single, R(P, geometry="homography", threshold=0.6), None),
        ("  + block 8", single, R(P, block=8), None),
        ("  + 256 keypoints", single, R(P, max_keypoints=256), None),
        (f"  + global multi-scale {scales}", multi, P, None),
        ("  + centred, 512 px 0.7, ms (one scale)", multi, R(MULTI_SCALE_SETTINGS, extra_scales=()), None),
        ("  + centred, 512+320 px (global 320)", single, MULTI_SCALE_SETTINGS, None),
        ("chosen re-rank, global 320 (2nd pass)", single, SINGLE_SCALE_SETTINGS, None),
        (f"chosen: ms {scales} + re-rank 512+320", multi, MULTI_SCALE_SETTINGS, None),
    ]
    rows = []
    for database, queries in pairs:
        q_csv = args.data / f"{queries}.csv"
        base_api = VPR(args.store, progress=False, embedder=single)
        base_city = city_for(database, single, model.model_id)
        for label, embedder, settings, illumination in levers:
            api = VPR(args.store, progress=False, embedder=embedder)
            city = city_for(database, embedder, model.model_id)
            api.build(city, args.data / f"{database}.csv")
            if illumination:
                api = VPR(
                    args.store,
                    progress=False,
                    embedder=QueryNormalizingEmbedder(embedder, lambda p: normalize_illumination(p, illumination)),
                )
            api.rerank_settings = settings
            row = run_pair(api, args.data, database, queries, city, settings is not None, args.rerank_k)
            row["method"] = label
            base_row: dict = {}
            add_latency(
                [base_row, row],
                [(base_api, base_city, False), (api, city, settings is not None)],
                q_csv,
                args.ablation_latency_queries,
                args.rerank_k,
            )
            if label == "global 320, base":
                row["added_ms"] = row["added_cpu_ms"] = None
            row["global_kb_per_image"] = embedder.descriptor_dim * 4 / 1024
            rows.append(row)
            print_table("", [row])
    print_table(
        "Ablation (each lever alone; +ms / +cpu vs the global 320 search, interleaved; +KB/img = gallery "
        "local features on disk; the global descriptor is 5 KB/img in every row)",
        rows,
    )
    return rows


if __name__ == "__main__":
    main()
