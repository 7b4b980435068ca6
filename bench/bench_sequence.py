"""Sequence search on Gardens Point Walking: sequence R@1 beside single-frame R@1, lengths 1, 5, 10, 20.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_sequence.py [--data ../shared/data/gardens_point]
                                                               [--store var/bench/sequence_store] [--rerank]

Each of the three pairs (database → queries) is searched through the product's own path
(vpr.search.LocalSearcher: search_descriptors for single frames, search_sequence for sequences) with
the served descriptor (multi-scale 320+512, ONNX Runtime; galleries and query descriptors built and
cached by bench/gp_walks.py). The query walk is one sequence in frame order, searched online: each
frame by the window of L frames ending at it, the first L−1 frames by those seen so far. A prediction is
right within ±2 frames of the query's (the gallery's `frame` column, read into `seq`).

Speeds: the walks were taken at about the same pace (1×); 2× keeps every second query frame, 0.5×
repeats each frame twice, so the line search must follow a drive at half or double the gallery's
spacing (the default speed range, 0.5-2 gallery places per frame). A second table compares, at L = 10
and 1×: the full matrix (the default up to 5,000 places), the top-100 candidates per frame from the
index (what a city past the cap gets, without the place contrast), no place contrast, no speed memory
(vpr.sequence), SeqSLAM's local contrast window
(radius 10) instead of the whole row, a narrow speed range (0.8-1.25), and the walk cut into requests of 32
frames (what a drive sent under the batch limit would get). ms/frame: the sequence search per frame (embedding excluded),
median of the lengths' runs. JSON goes to var/bench/sequence.json. The data is read from shared/.

Synthetic drives (`--parts drives`, bench/drive_walks.py): city seed 31's route, its 61 panoramas (7
crops each) ordered along the streets by `seq`, and dash-cam drives along it at 0.5×, 1× and 2× the
gallery's spacing (120, 60 and 30 frames, vpr.synthetic_drives), each one sequence searched online as
above. A frame is right when its top-1 crop's panorama lies within ±2 places (27 m) of the panorama
nearest the frame. The issue's goal: at L = 10, 0.5× and 2× at least the 1× figure minus 0.05.

`--rerank` adds re-ranked sequences beside each row (rerank with sequence: each frame's top RERANK_K
candidates spatially verified first, their inliers weighing in the line search, vpr.sequence), the
single frames re-ranked beside them, and at L = 10 the verification weights of WEIGHTS: the suite that
chose vpr.sequence.DEFAULT_VERIFICATION_WEIGHT (all three pairs and the drives, every speed).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from drive_walks import GALLERY, drive, drive_descriptors, prepare_drives
from gp_walks import DEFAULT_DATA, api_for, city_of, prepare, query_descriptors, walk

from vpr.images import decode_image
from vpr.search import QueryLocalFeatures, SearchOptions
from vpr.sequence import SequenceOptions

PAIRS = [("day_right", "night_right"), ("day_left", "night_right"), ("day_left", "day_right")]
LENGTHS = (1, 5, 10, 20)
TOLERANCE = 2  # frames
SPEEDS = {"1x": None, "2x": "every second frame", "0.5x": "each frame twice"}
RERANK_K = 20  # the gateway's rerank_candidates and VPR.search's rerank_k
REQUEST_FILES = 32  # the gateway's max_files_per_request: a batch of images, not a sequence
WEIGHTS = (0.5, 1.0, 2.0, 4.0)


def frame_features(api, paths: list[str]) -> tuple[np.ndarray, QueryLocalFeatures]:
    """The frames' descriptors and local features from the same passes, as a re-ranked search makes them."""
    reranker = api.reranker()
    pixels = [decode_image(Path(path).read_bytes()).pixels for path in paths]
    descriptors, local = reranker.query_features(pixels)
    return descriptors, QueryLocalFeatures(local, reranker.extractor.settings_id)


def retimed_local(local: QueryLocalFeatures, frames: np.ndarray, speed: str) -> QueryLocalFeatures:
    """The frames' local features at another pace, frame for frame as `retimed` gives their descriptors."""
    order, _ = retimed(np.arange(len(local.features)), frames, speed)
    return local._replace(features=[local.features[i] for i in order])


def rerank_columns(row: dict, searcher, d, options, local, truth, gallery, thumbs=None) -> None:
    """Re-ranked single frames, re-ranked sequences per length, and at L = 10 each weight of WEIGHTS."""
    reranked = SearchOptions(k=options.k, cities=options.cities, rerank_k=RERANK_K)
    row["rr_single"] = recall_at_1(searcher.search_descriptors(d, reranked, local), truth, gallery)
    for length in LENGTHS:
        sequence = SequenceOptions(length=length)
        results, row[f"rr_ms{length}"] = run_sequence(searcher, d, reranked, sequence, local, thumbs)
        row[f"rr_L{length}"] = recall_at_1(results, truth, gallery)
    for weight in WEIGHTS:
        sequence = SequenceOptions(length=10, verification_weight=weight)
        results = run_sequence(searcher, d, reranked, sequence, local, thumbs)[0]
        row[f"rr_w{weight:g}"] = recall_at_1(results, truth, gallery)


def print_rerank(rows: list[dict], label: str, plain: str = "L") -> None:
    """`plain`: the rows' key prefix of the plain sequences' R@1 (bench_sequence_tiny's "auto_L")."""
    print(f"\nRe-ranked (top {RERANK_K} per frame verified), R@1: plain / re-ranked")
    print(f"| {label} | speed | single frame | " + " | ".join(f"L={n}" for n in LENGTHS) + " |")
    print("|---|---|---|" + "---|" * len(LENGTHS))
    for r in rows:
        cells = " | ".join(f"{r[f'{plain}{n}']:.3f} / {r[f'rr_L{n}']:.3f}" for n in LENGTHS)
        print(f"| {r.get('pair', '')} | {r['speed']} | {r['single']:.3f} / {r['rr_single']:.3f} | {cells} |")
    print(f"\nL = 10, re-ranked, by verification weight (default {SequenceOptions().verification_weight:g})")
    print(f"| {label} | speed | " + " | ".join(f"w={w:g}" for w in WEIGHTS) + " |")
    print("|---|---|" + "---|" * len(WEIGHTS))
    for r in rows:
        print(f"| {r.get('pair', '')} | {r['speed']} | " + " | ".join(f"{r[f'rr_w{w:g}']:.3f}" for w in WEIGHTS) + " |")
    means = "  ".join(f"w={w:g} {np.mean([r[f'rr_w{w:g}'] for r in rows]):.4f}" for w in WEIGHTS)
    print(f"mean over these {len(rows)} rows: {means}")


def retimed(descriptors: np.ndarray, frames: np.ndarray, speed: str) -> tuple[np.ndarray, np.ndarray]:
    """The walk at another pace: 2× keeps every second frame, 0.5× shows each frame twice."""
    if speed == "2x":
        return descriptors[::2], frames[::2]
    if speed == "0.5x":
        return np.repeat(descriptors, 2, axis=0), np.repeat(frames, 2)
    return descriptors, frames


def recall_at_1(results, truth: np.ndarray, gallery) -> float:
    """Share of frames whose top-1 lies within TOLERANCE frames of the truth (`seq` = the gallery frame)."""
    top = [preds[0].item_key for preds in results]
    seq = {item["key"]: item["seq"] for item in gallery.items.items_at(range(len(gallery.items)))}
    return float(np.mean([abs(seq[key] - int(t)) <= TOLERANCE for key, t in zip(top, truth)]))


def run_sequence(searcher, descriptors, options, sequence, local=None, thumbs=None) -> tuple[list, float]:
    started = time.perf_counter()
    results = searcher.search_sequence(descriptors, options, sequence, thumbs, local)
    return results, 1000 * (time.perf_counter() - started) / len(descriptors)


def bench_drives(api, root: Path, rerank: bool) -> list[dict]:
    """Sequence R@1 beside single frames on the synthetic drives, per speed and length."""
    files = prepare_drives(api, root)
    searcher = api.searcher()
    gallery = api.store.open(GALLERY)
    if rerank:
        api.prepare_rerank(GALLERY)
    options = SearchOptions(k=1, cities=(GALLERY,))
    rows = []
    for speed, csv_path in files["drives"].items():
        descriptors, truth = drive_descriptors(api, csv_path), drive(csv_path)[1]
        row = {"speed": speed, "frames": len(descriptors)}
        row["single"] = recall_at_1(searcher.search_descriptors(descriptors, options), truth, gallery)
        for length in LENGTHS:
            results, row[f"ms{length}"] = run_sequence(searcher, descriptors, options, SequenceOptions(length=length))
            row[f"L{length}"] = recall_at_1(results, truth, gallery)
        if rerank:
            d, local = frame_features(api, drive(csv_path)[0])
            rerank_columns(row, searcher, d, options, local, truth, gallery)
        rows.append(row)
        print(
            f"drives {speed:>4} frames {len(descriptors):>3} single {row['single']:.3f}  "
            + "  ".join(f"L={n} {row[f'L{n}']:.3f}" for n in LENGTHS),
            flush=True,
        )
    print("\nSynthetic drives (seed 31), R@1 within ±2 places, online, default options")
    print("| speed | frames | single frame | L=1 | L=5 | L=10 | L=20 |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        cells = " | ".join(f"{row[f'L{n}']:.3f}" for n in LENGTHS)
        print(f"| {row['speed']} | {row['frames']} | {row['single']:.3f} | {cells} |")
    at = {row["speed"]: row["L10"] for row in rows}
    worst = min(at["0.5x"], at["2x"])
    print(
        f"goal L=10: min(0.5×, 2×) {worst:.3f} ≥ 1× {at['1x']:.3f} − 0.05: {'met' if worst >= at['1x'] - 0.05 else 'NOT met'}"
    )
    if rerank:
        print_rerank(rows, "drive")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--store", type=Path, default=Path("var/bench/sequence_store"))
    parser.add_argument("--out", type=Path, default=Path("var/bench"))
    parser.add_argument("--drives", type=Path, default=Path("var/bench/drives"), help="where drives are rendered")
    parser.add_argument("--parts", default="gp,drives", help="gp (Gardens Point), drives (synthetic), or both")
    parser.add_argument("--rerank", action="store_true", help="also re-ranked sequences (and the weights)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    parts = set(args.parts.split(","))
    if "drives" in parts:
        drives = bench_drives(api_for(args.store), args.drives, args.rerank)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "sequence_drives.json").write_text(json.dumps(drives, indent=2))
    if "gp" not in parts:
        return
    api = prepare(args.store, args.data)
    searcher = api.searcher()
    rows, variants, timings = [], [], []
    for database, queries in PAIRS:
        city = city_of(database)
        gallery = api.store.open(city)
        options = SearchOptions(k=1, cities=(city,))
        descriptors = query_descriptors(api, args.data, queries)
        paths, frames = walk(args.data, queries)
        pair = f"{database} → {queries}"
        if args.rerank:
            api.prepare_rerank(city)
            reranked_descriptors, local = frame_features(api, paths)
        for speed in SPEEDS:
            d, truth = retimed(descriptors, frames, speed)
            row = {"pair": pair, "speed": speed, "frames": len(d)}
            row["single"] = recall_at_1(searcher.search_descriptors(d, options), truth, gallery)
            for length in LENGTHS:
                results, ms = run_sequence(searcher, d, options, SequenceOptions(length=length))
                row[f"L{length}"] = recall_at_1(results, truth, gallery)
                timings.append(ms)
            if args.rerank:
                rd, _ = retimed(reranked_descriptors, frames, speed)
                rerank_columns(row, searcher, rd, options, retimed_local(local, frames, speed), truth, gallery)
            rows.append(row)
            print(
                f"{pair:<26} {speed:>4} single {row['single']:.3f}  "
                + "  ".join(f"L={n} {row[f'L{n}']:.3f}" for n in LENGTHS),
                flush=True,
            )
        for label, sequence in (
            ("full matrix (default)", SequenceOptions(length=10)),
            ("top-100 candidates", SequenceOptions(length=10, full_matrix_max_places=0, candidates=100)),
            ("no place contrast", SequenceOptions(length=10, place_contrast=False)),
            ("no speed memory", SequenceOptions(length=10, speed_memory=0)),
            ("local contrast r=10", SequenceOptions(length=10, contrast_radius=10)),
            ("speeds 0.8-1.25", SequenceOptions(length=10, min_speed=0.8, max_speed=1.25)),
        ):
            results, ms = run_sequence(searcher, descriptors, options, sequence)
            variants.append({"pair": pair, "variant": label, "L10": recall_at_1(results, frames, gallery), "ms": ms})
        # The walk cut into requests of REQUEST_FILES frames, as a client held to a batch's file limit would
        # send it: each request's lines start afresh.
        started, results = time.perf_counter(), []
        for first in range(0, len(descriptors), REQUEST_FILES):
            results += searcher.search_sequence(descriptors[first : first + REQUEST_FILES], options, SequenceOptions())
        ms = 1000 * (time.perf_counter() - started) / len(descriptors)
        label = f"requests of {REQUEST_FILES} frames"
        variants.append({"pair": pair, "variant": label, "L10": recall_at_1(results, frames, gallery), "ms": ms})
    print()
    print(
        f"R@1 within ±{TOLERANCE} frames, online (frame t scored by frames ≤ t), speeds 0.5-2, whole-row contrast, "
        "place contrast, speed memory 40 frames"
    )
    print("| database → queries | speed | frames | single frame | L=1 | L=5 | L=10 | L=20 |")
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        cells = " | ".join(f"{row[f'L{n}']:.3f}" for n in LENGTHS)
        print(f"| {row['pair']} | {row['speed']} | {row['frames']} | {row['single']:.3f} | {cells} |")
    print()
    print("L = 10, 1×: variants (ms/frame = sequence search per frame, embedding excluded)")
    print("| database → queries | variant | R@1 | ms/frame |")
    print("|---|---|---|---|")
    for v in variants:
        print(f"| {v['pair']} | {v['variant']} | {v['L10']:.3f} | {v['ms']:.1f} |")
    print(f"\nsequence search, default options: median {statistics.median(timings):.1f} ms/frame over all runs")
    if args.rerank:
        print_rerank(rows, "database → queries")
        rerank_ms = [r[f"rr_ms{n}"] for r in rows for n in LENGTHS]
        print(f"re-ranked sequence search: median {statistics.median(rerank_ms):.1f} ms/frame (verification included)")
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / "sequence.json"
    out.write_text(json.dumps({"rows": rows, "variants": variants, "model_id": api.embedder.model_id}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
