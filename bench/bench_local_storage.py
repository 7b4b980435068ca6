"""Compact local features for re-ranking: bytes per gallery crop on disk against re-ranked R@1, per variant.

    PYTHONPATH=. .venv/bin/python bench/bench_local_storage.py [--only NAME,...] [--variants NAME,...]
                                     [--synthetic-queries 200] [--out var/bench/local_storage.json]

Conditions are the validation suite's (bench/bench_suite.py: Gardens Point's pairs, their degraded variants,
the synthetic conditions); --only names a subset (bench_suite's names, e.g. "gp day_left→night_right",
"gp day_right→night_right long64", "synthetic repetitive-day"). Each condition is built once and searched
once through the served descriptor (multi-scale 320+512 in ONNX Runtime, top 20); the block-10 maps of its
gallery and of its queries are computed once, and every variant's features are made from the same maps
(vpr.rerank.features_from_map, through a LocalFeatureExtractor of the variant's settings), so the variants
differ only by their storage format. Every variant re-ranks with the served verification and scoring
settings and seed (vpr.rerank.rerank); "full" is the served format itself (MULTI_SCALE_SETTINGS), the
baseline. Bytes per crop are the mean size of `LocalFeatures.to_bytes()`, what the gallery cache writes
per file. Prints one table per condition and a summary (the largest R@1 loss against "full" of each
variant over the measured conditions), and writes everything as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_gardens_point import DEFAULT_DATA  # noqa: E402
from bench_suite import K, query_pixels, read_queries, suite_conditions  # noqa: E402

from vpr.api import VPR  # noqa: E402
from vpr.geo import haversine_m  # noqa: E402
from vpr.images import decode_image, resize_long_side  # noqa: E402
from vpr.rerank.extractor import LocalFeatureExtractor  # noqa: E402
from vpr.rerank.reranker import rerank  # noqa: E402
from vpr.rerank.settings import COMPACT_SETTINGS, MULTI_SCALE_SETTINGS  # noqa: E402

RADIUS_M = 25.0
S = MULTI_SCALE_SETTINGS


def _v(**fields):
    return dataclasses.replace(S, **fields)


# name -> settings (only the extraction fields differ from the served ones)
VARIANTS = {
    "full": S,  # served today: every cell, 112 channels, int8
    "compact": COMPACT_SETTINGS,  # the frozen compact format
    # symmetric: the query's features are made as the gallery's
    "top384+128 bin112": _v(max_keypoints=384, extra_keypoints=128, storage="binary"),
    "top192+64 pca32 int8": _v(max_keypoints=192, extra_keypoints=64, projection=32),
    "top640+160 pca64 bin": _v(max_keypoints=640, extra_keypoints=160, projection=64, storage="binary"),
    "all pca32 bin": _v(projection=32, storage="binary"),
    # asymmetric (full_query): the query keeps every cell at int8
    "A top384+128 bin112": _v(max_keypoints=384, extra_keypoints=128, storage="binary", full_query=True),
    "A top448+64 bin112": _v(max_keypoints=448, extra_keypoints=64, storage="binary", full_query=True),
    "A top384+128 bin112 centred": _v(
        max_keypoints=384, extra_keypoints=128, storage="binary", full_query=True, keypoint_score="centred"
    ),
    "A top160+48 int8": _v(max_keypoints=160, extra_keypoints=48, full_query=True),
    "A top192+64 pca32 int8": _v(max_keypoints=192, extra_keypoints=64, projection=32, full_query=True),
    "A top640+160 pca64 bin": _v(
        max_keypoints=640, extra_keypoints=160, projection=64, storage="binary", full_query=True
    ),
    "A all pca32 bin": _v(projection=32, storage="binary", full_query=True),
    # single levers, for the table (not within 8 KB)
    "all pca32 int8": _v(projection=32),
    "all bin112": _v(storage="binary"),
    "A all bin112": _v(storage="binary", full_query=True),
    "top256+96 int8": _v(max_keypoints=256, extra_keypoints=96),
    "A top256+96 int8": _v(max_keypoints=256, extra_keypoints=96, full_query=True),
}
DEFAULT_CONDITIONS = [
    "gp day_right→night_right",
    "gp day_left→night_right",
    "gp day_left→day_right",
    "gp day_right→night_right long64",
    "gp day_left→night_right jpeg20",
    "gp day_left→day_right right-cut",
    "synthetic synthetic-night",
    "synthetic repetitive-day",
]


def maps_of(extractor: LocalFeatureExtractor, pixels: np.ndarray) -> list[torch.Tensor]:
    """The block's maps of a gallery image at the served scales (the gallery cache's own extraction)."""
    out = []
    for level in (extractor, *extractor.levels):
        out.append(level.feature_maps(level.prepare(pixels)[None])[0])
    return out


def features(extractor: LocalFeatureExtractor, maps: list[torch.Tensor], query: bool = False):
    parts = [level.from_map(m, query) for level, m in zip((extractor, *extractor.levels), maps)]
    return dataclasses.replace(parts[0], levels=tuple(parts[1:]))


def measure(api: VPR, cond, variants: dict) -> dict:
    t0 = time.time()
    cond.build(api)
    gallery = api.store.open(cond.city)
    embedder = api.embedder
    served = LocalFeatureExtractor(embedder, S)
    extractors = {name: LocalFeatureExtractor(embedder, s) for name, s in variants.items()}
    items = list(gallery.items.iter_items())
    position = {item["key"]: i for i, item in enumerate(items)}
    stored = {name: [] for name in variants}
    sizes = {name: [] for name in variants}
    for item in items:
        maps = maps_of(served, decode_image(item["path"]).pixels)
        for name, extractor in extractors.items():
            f = features(extractor, maps)
            stored[name].append(f)
            sizes[name].append(len(f.to_bytes()))
    shape = decode_image(items[0]["path"]).pixels.shape
    t_gallery = time.time() - t0
    queries = read_queries(cond.queries_csv)
    hits = {name: [] for name in ["global", *variants]}
    seconds = {name: 0.0 for name in variants}
    sides = [S.long_side, *S.extra_scales]
    for qpath, lat, lng in queries:
        pixels = query_pixels(qpath, cond.degrade)
        descriptor, maps = embedder.embed_image(pixels, S.block, sides)
        missing = [side for side in sides if side not in maps]
        for side in missing:  # an engine that does not capture the block: a partial pass, as the product takes
            level = (served, *served.levels)[sides.index(side)]
            maps[side] = level.feature_maps(resize_long_side(pixels, side)[None])[0]
        [row] = gallery.search(descriptor.numpy()[None], K, embedder.model_id)
        distances = [d for d, _ in row]
        found = gallery.items.items_at([p for _, p in row])
        correct = haversine_m(lat, lng, np.array([i["lat"] for i in found]), np.array([i["lng"] for i in found]))
        correct = correct <= RADIUS_M
        hits["global"].append(bool(correct[0]))
        index = [position[i["key"]] for i in found]
        for name, extractor in extractors.items():
            start = time.perf_counter()
            query = features(extractor, [maps[side] for side in sides], query=True)
            result = rerank(query, [stored[name][i] for i in index], distances, variants[name])
            seconds[name] += time.perf_counter() - start
            hits[name].append(bool(correct[result.order[0]]))
    rows = {
        name: {
            "bytes_per_crop": float(np.mean(sizes[name])),
            "cells_per_crop": float(np.mean([f.count + sum(lv.count for lv in f.levels) for f in stored[name]])),
            "r1": float(np.mean(hits[name])),
            "ms_per_query": 1000.0 * seconds[name] / max(len(queries), 1),
            "settings_id": extractors[name].settings_id,
        }
        for name in variants
    }
    return {
        "condition": cond.name,
        "gallery_items": len(items),
        "gallery_image_shape": list(shape),
        "queries": len(queries),
        "global_r1": float(np.mean(hits["global"])),
        "variants": rows,
        "seconds": {"gallery": t_gallery, "total": time.time() - t0},
    }


def print_condition(result: dict) -> None:
    full = result["variants"]["full"]
    h, w = result["gallery_image_shape"][:2]
    print(
        f"\n{result['condition']}: {result['gallery_items']} gallery images {w}×{h}, {result['queries']} queries, "
        f"global R@1 {result['global_r1']:.3f} ({result['seconds']['total']:.0f} s)"
    )
    print(f"  {'variant':<24} {'bytes/crop':>10} {'×full':>7} {'cells':>6} {'R@1':>6} {'Δ full':>7} {'ms/q':>6}")
    for name, row in result["variants"].items():
        print(
            f"  {name:<24} {row['bytes_per_crop']:10.0f} {row['bytes_per_crop'] / full['bytes_per_crop']:7.3f}"
            f" {row['cells_per_crop']:6.0f} {row['r1']:6.3f} {row['r1'] - full['r1']:+7.3f}"
            f" {row['ms_per_query']:6.1f}",
            flush=True,
        )


def summary(results: list[dict]) -> dict:
    out = {}
    for name in results[0]["variants"]:
        losses = [r["variants"]["full"]["r1"] - r["variants"][name]["r1"] for r in results]
        out[name] = {
            "worst_loss": float(max(losses)),
            "mean_delta": float(-np.mean(losses)),
            "bytes_per_crop": {r["condition"]: r["variants"][name]["bytes_per_crop"] for r in results},
            "within_0.01_everywhere": bool(max(losses) <= 0.01 + 1e-9),
        }
    print(f"\n{'variant':<24} {'worst R@1 loss':>15} {'mean Δ':>8} {'within 0.01':>12}")
    for name, row in out.items():
        print(
            f"{name:<24} {row['worst_loss']:15.3f} {row['mean_delta']:+8.3f} {str(row['within_0.01_everywhere']):>12}"
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default=",".join(DEFAULT_CONDITIONS), help="Suite condition names (,).")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="Keys of VARIANTS (,); full always.")
    parser.add_argument("--synthetic", type=Path, default=Path("var/bench/suite_synthetic"))
    parser.add_argument("--synthetic-queries", type=int, default=200)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--store", type=Path, default=Path("var/bench/local_storage_store"))
    parser.add_argument("--out", type=Path, default=Path("var/bench/local_storage.json"))
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    names = ["full", *[n for n in args.variants.split(",") if n and n != "full"]]
    variants = {n: VARIANTS[n] for n in names}
    wanted = [n for n in args.only.split(",") if n]
    parts = {"gp" if " " not in n[3:] else "gp-degraded" for n in wanted if n.startswith("gp ")}
    parts |= {"synthetic"} if any(n.startswith("synthetic ") for n in wanted) else set()
    conds = suite_conditions(parts, args.data, args.synthetic, args.synthetic_queries)
    conds = sorted((c for c in conds if c.name in wanted), key=lambda c: wanted.index(c.name))
    missing = set(wanted) - {c.name for c in conds}
    if missing:
        raise SystemExit(f"unknown conditions: {sorted(missing)}")
    api = VPR(args.store, progress=False, engine="onnxruntime")
    results = []
    for cond in conds:
        results.append(measure(api, cond, variants))
        print_condition(results[-1])
    report = {
        "date": time.strftime("%Y-%m-%d"),
        "radius_m": RADIUS_M,
        "k": K,
        "served_settings": S.to_dict(),
        "variants": {n: dataclasses.asdict(s) for n, s in variants.items()},
        "conditions": results,
        "summary": summary(results),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
