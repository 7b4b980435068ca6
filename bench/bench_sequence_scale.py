"""Sequence search past the full-matrix cap: memory and time on a big synthetic city.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_sequence_scale.py [--items 1000000] [--dim 256]
                                                                     [--frames 100] [--crops 7]

Publishes --items unit descriptors as panoramas of --crops crops each (with a `seq` column, streamed in
chunks as bench_store.py does), opens the version, and searches a drive of --frames frames along it
(each frame a noisy copy of one crop of consecutive panoramas) as a sequence: the top-K path, since the
city is far past vpr.sequence.DEFAULT_FULL_MATRIX_MAX_PLACES. Reports anonymous RSS (/proc/self/status
RssAnon) after opening, what the gallery order adds, its peak during the sequence search, the same for a single-frame search of the
frames for comparison, what the full difference matrix would have taken, ms per frame, and R@1 (the
right panorama). Writes var/bench/bench_sequence_scale.json.

With --thumbs every crop also stores a thumbnail (2,048 random bytes, vpr.pixels) and the drive's frames
a noisy copy of their crop's: the sequence search then runs a third time with raw pixels, whose memory and
time are reported beside (the full matrix over every thumbnail below the cap, the candidates' above it).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_store import PeakAnon, status_kb  # noqa: E402

from vpr.gallery.store import GalleryStore  # noqa: E402
from vpr.pixels import THUMB_BYTES  # noqa: E402
from vpr.search import SearchOptions, sequence_search_city  # noqa: E402
from vpr.sequence import SequenceOptions  # noqa: E402
from vpr.sequence_gallery import gallery_order  # noqa: E402

MODEL_ID = "bench-model"
CHUNK = 1 << 16


def chunks(items: int, dim: int, crops: int, thumbs: bool = False):
    for start in range(0, items, CHUNK):
        count = min(CHUNK, items - start)
        positions = np.arange(start, start + count)
        pixels = thumb_rows(start, count) if thumbs else None
        table = [
            {
                "key": f"p{p // crops}_{p % crops}",
                "path": f"/bench/{p}.jpg",
                "lat": 45.0 + (p // crops) * 1e-5,
                "lng": 7.6,
                "pano_id": f"p{p // crops}",
                "crop_index": int(p % crops),
                "seq": int(p // crops),
                "thumb": None if pixels is None else pixels[p - start].tobytes(),
            }
            for p in positions
        ]
        yield table, rng_rows(start, count, dim)


def thumb_rows(start: int, count: int) -> np.ndarray:
    return np.random.default_rng([start, 2]).integers(0, 256, (count, THUMB_BYTES), dtype=np.uint8)


def rng_rows(start: int, count: int, dim: int) -> np.ndarray:
    rng = np.random.default_rng(start)  # one stream per chunk: fast, and the frames re-derive it
    block = rng.standard_normal((count, dim)).astype(np.float32)
    return block / np.linalg.norm(block, axis=1, keepdims=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--items", type=int, default=1_000_000)
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--crops", type=int, default=7)
    parser.add_argument("--noise", type=float, default=3.5)
    parser.add_argument("--out", type=Path, default=Path("var/bench"))
    parser.add_argument("--thumbs", action="store_true", help="also thumbnails, and a search with raw pixels")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir="var") as folder:
        store = GalleryStore(Path(folder))
        started = time.perf_counter()
        items = (table for table, _ in chunks(args.items, args.dim, args.crops, args.thumbs))
        descriptors = (block for _, block in chunks(args.items, args.dim, args.crops))
        store.publish("big", items, descriptors, MODEL_ID, "flat")
        publish_s = time.perf_counter() - started
        gallery = store.open("big")
        pa.default_memory_pool().release_unused()  # the publish's cached scratch, so the next delta is the order's
        before_order = status_kb("RssAnon") * 1024
        places = gallery_order(gallery).places  # the order (an int32 per crop), kept with the version
        # Arrow's allocator keeps the order's freed scratch (string columns) cached; handed back, what is
        # left is what the order holds.
        pa.default_memory_pool().release_unused()
        order_mb = (status_kb("RssAnon") * 1024 - before_order) / 2**20
        # The drive: crop 0 of panoramas 1000, 1001, ... (1×), each a noisy copy.
        truth = 1000 + np.arange(args.frames)
        positions = truth * args.crops
        clean = gallery.descriptors(positions)
        noise = (
            np.random.default_rng(1).standard_normal(clean.shape).astype(np.float32) * args.noise / np.sqrt(args.dim)
        )
        frames = clean + noise
        frames /= np.linalg.norm(frames, axis=1, keepdims=True)
        after_open = status_kb("RssAnon") * 1024
        options = SearchOptions(k=5)
        with PeakAnon() as single_peak:
            t = time.perf_counter()
            single = gallery.search(frames, 5, MODEL_ID)
            single_ms = 1000 * (time.perf_counter() - t) / args.frames
        with PeakAnon() as sequence_peak:
            t = time.perf_counter()
            result = sequence_search_city(gallery, frames, MODEL_ID, options, SequenceOptions())
            sequence_ms = 1000 * (time.perf_counter() - t) / args.frames
        if args.thumbs:
            # Each frame's thumbnail: its crop's, each pixel moved by up to ±40 grey levels.
            stored = np.frombuffer(b"".join(gallery.items.thumbnails(positions)), np.uint8).reshape(-1, THUMB_BYTES)
            jitter = np.random.default_rng(3).integers(-40, 41, stored.shape)
            thumbs = np.clip(stored.astype(np.int16) + jitter, 0, 255).astype(np.uint8)
            with PeakAnon() as pixels_peak:
                t = time.perf_counter()
                with_pixels = sequence_search_city(gallery, frames, MODEL_ID, options, SequenceOptions(), thumbs)
                pixels_ms = 1000 * (time.perf_counter() - t) / args.frames
        pano = gallery.items.column("pano_id")
        single_r1 = np.mean([int(pano[row[0][1]].as_py()[1:]) == t for row, t in zip(single, truth)])
        sequence_r1 = np.mean([int(pano[row[0].position].as_py()[1:]) == t for row, t in zip(result, truth)])
        report = {
            "items": args.items,
            "places": places,
            "dim": args.dim,
            "frames": args.frames,
            "publish_s": round(publish_s, 1),
            "anon_after_open_mb": round(after_open / 2**20, 1),
            "order_added_mb": round(order_mb, 1),
            "single_peak_added_mb": round((single_peak.peak - after_open) / 2**20, 1),
            "sequence_peak_added_mb": round((sequence_peak.peak - after_open) / 2**20, 1),
            "full_matrix_would_be_mb": round(args.frames * places * 4 / 2**20, 1),
            "single_ms_per_frame": round(single_ms, 1),
            "sequence_ms_per_frame": round(sequence_ms, 1),
            "single_r1": float(single_r1),
            "sequence_r1_L10": float(sequence_r1),
        }
        if args.thumbs:
            report["pixels_sequence_peak_added_mb"] = round((pixels_peak.peak - after_open) / 2**20, 1)
            report["pixels_sequence_ms_per_frame"] = round(pixels_ms, 1)
            report["pixels_sequence_r1_L10"] = float(
                np.mean([int(pano[row[0].position].as_py()[1:]) == t for row, t in zip(with_pixels, truth)])
            )
    for name, value in report.items():
        print(f"{name:>26}: {value}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_sequence_scale.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
