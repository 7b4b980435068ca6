"""Sequence search on tiny frames through the product: R@1 with and without raw pixels, L = 1, 5, 10, 20.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_sequence_tiny.py [--data ../shared/data/gardens_point]

Gardens Point shrunk to 64×32 and 64×36 grey frames (bench/gp_tiny.py). The galleries (day_right,
day_left) are built by VPR.build from the tiny frames' manifests, so each item's thumbnail is the one
a build stores (vpr.pixels); the query walks go through LocalSearcher.search_sequence with the served
descriptors (cached by gp_tiny.py) and the thumbnails VPR.search makes from the same frames
(vpr.pixels.query_thumbnails), under pixels="off" and the default "auto" (tiny frames: on). Speeds as
bench_sequence.py: 1×, 2× (every second frame), 0.5× (each frame twice). R@1 within ±2 frames, online.
JSON goes to var/bench/sequence_tiny.json. The data is read from shared/, never copied. `--rerank` adds
re-ranked sequences (with pixels) and the verification weights, as bench_sequence.py --rerank.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from bench_sequence import (
    LENGTHS,
    PAIRS,
    frame_features,
    print_rerank,
    recall_at_1,
    rerank_columns,
    retimed,
    retimed_local,
)
from gp_tiny import SIZES, tiny_descriptors, tiny_paths, tiny_walk
from gp_walks import DEFAULT_DATA, api_for
from PIL import Image

from vpr.pixels import query_thumbnails
from vpr.search import SearchOptions
from vpr.sequence import SequenceOptions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, default=Path("var/bench"))
    parser.add_argument("--store", type=Path, default=Path("var/bench/tiny_store"))
    parser.add_argument("--speeds", default="1x,2x,0.5x")
    parser.add_argument("--rerank", action="store_true", help="also re-ranked sequences (bench_sequence.py --rerank)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    api = api_for(args.store)
    searcher = api.searcher()
    tiny = args.out / "gp_tiny"
    rows = []
    for size in SIZES:
        for database, queries in PAIRS:
            city = f"gp-tiny-{size}-{database.replace('_', '-')}"
            api.build(city, tiny_walk(args.data, tiny, size, database))
            gallery = api.store.open(city)
            walk_csv = tiny_walk(args.data, tiny, size, queries)
            paths, frames = tiny_paths(walk_csv)
            frames_pixels = [np.asarray(Image.open(p).convert("RGB")) for p in paths]
            thumbs_all = query_thumbnails(frames_pixels, "auto")
            descriptors_all = tiny_descriptors(api, walk_csv)
            options = SearchOptions(k=1, cities=(city,))
            if args.rerank:
                api.prepare_rerank(city)
                reranked_all, local_all = frame_features(api, paths)
            for speed in args.speeds.split(","):
                d, truth = retimed(descriptors_all, frames, speed)
                thumbs, _ = retimed(thumbs_all, frames, speed)
                row = {"size": size, "pair": f"{database} → {queries}", "speed": speed}
                row["single"] = recall_at_1(searcher.search_descriptors(d, options), truth, gallery)
                for mode in ("off", "auto"):
                    for length in LENGTHS:
                        started = time.perf_counter()
                        results = searcher.search_sequence(
                            d, options, SequenceOptions(length=length, pixels=mode), thumbs
                        )
                        row[f"{mode}_ms"] = 1000 * (time.perf_counter() - started) / len(d)
                        row[f"{mode}_L{length}"] = recall_at_1(results, truth, gallery)
                if args.rerank:
                    rd, _ = retimed(reranked_all, frames, speed)
                    local = retimed_local(local_all, frames, speed)
                    rerank_columns(row, searcher, rd, options, local, truth, gallery, thumbs)
                rows.append(row)
                print(
                    f"{size} {row['pair']:<26} {speed:>4} single {row['single']:.3f} | "
                    + " | ".join(
                        f"{mode}: " + " ".join(f"{row[f'{mode}_L{n}']:.3f}" for n in LENGTHS)
                        for mode in ("off", "auto")
                    ),
                    flush=True,
                )
    print("\nR@1 within ±2 frames, online; descriptor only (pixels=off) / with pixels (pixels=auto, the default)")
    print(
        "| size | database → queries | speed | single | "
        + " | ".join(f"L={n}" for n in LENGTHS)
        + " | ms/frame at L=20 |"
    )
    print("|---|---|---|---|" + "---|" * (len(LENGTHS) + 1))
    for r in rows:
        cells = " | ".join(f"{r[f'off_L{n}']:.3f} / {r[f'auto_L{n}']:.3f}" for n in LENGTHS)
        print(
            f"| {r['size']} | {r['pair']} | {r['speed']} | {r['single']:.3f} | {cells} | {r['off_ms']:.1f} / {r['auto_ms']:.1f} |"
        )
    for mode in ("off", "auto"):
        means = [np.mean([r[f"{mode}_L{n}"] for r in rows]) for n in LENGTHS]
        print(f"mean pixels={mode}: " + "  ".join(f"L={n} {m:.3f}" for n, m in zip(LENGTHS, means)))
    if args.rerank:
        print_rerank([{**r, "pair": f"{r['size']} {r['pair']}"} for r in rows], "size, pair", plain="auto_L")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "sequence_tiny.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
