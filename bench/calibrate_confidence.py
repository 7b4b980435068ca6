"""Fits the served descriptor's confidence calibration on a synthetic city, then reports it on Gardens Point.

    .venv/bin/python bench/calibrate_confidence.py [--data ../shared/data/gardens_point] [--out var/bench]
                                                   [--work /tmp/vpr-calibration] [--seed 7] [--no-write]

1. Renders a synthetic city (vpr.synthetic, its own name and seed: the demo cities use seeds 0-2) with day
   and night queries, builds its gallery with the default served descriptor (vpr.multiscale.DEFAULT_LONG_SIDES
   in ONNX Runtime, as the embedders serve it), searches every query for the top k (the gateway's default 10),
   labels each query with its first candidate within 25 m (or "none"), and fits T and d₀ by maximum
   likelihood (vpr.calibration.fit). The result goes into --calibration under the model id.
2. On Gardens Point's three pairs (read from shared/, never copied) it compares the uncalibrated softmax
   (vpr.search.confidences without calibration, the baseline, measured in the same run) with the
   calibrated confidence: expected calibration error (10 bins, top-1 confidence vs top-1 within 25 m),
   the share of real queries flagged no_match, and the share of 20 generated junk images (flat grey and
   noise) flagged, searched against the same databases.

Prints a table, writes JSON and a reliability plot PNG to --out. Descriptors are cached under --work
(the gallery store keeps the galleries', .npy files the queries'), so a re-run only fits and reports.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch

from vpr.api import VPR
from vpr.calibration import PACKAGED_CALIBRATIONS, Calibration, expected_calibration_error, fit
from vpr.datasets import read_manifest
from vpr.geo import haversine_m
from vpr.search import SearchOptions, confidences

PAIRS = [("day_right", "night_right"), ("day_left", "night_right"), ("day_left", "day_right")]
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gardens_point"
RADIUS_M = 25.0
CITY = "calibration"  # not a demo city: its own world (the renderer keys its RNG by name and seed)
CITY_CENTRE = (45.0703, 7.6869)
JUNK_SIZE = (480, 640)


def cached_descriptors(embedder, paths: list[str], work: Path, name: str) -> np.ndarray:
    """The descriptors of `paths`, from a .npy under `work` keyed by model id and the paths."""
    key = hashlib.sha1((embedder.model_id + "\n" + "\n".join(paths)).encode()).hexdigest()[:12]
    cache = work / f"{name}-{key}.npy"
    if cache.exists():
        return np.load(cache)
    descriptors = embedder.embed_files(paths)
    np.save(cache, descriptors)
    return descriptors


def junk_images(count: int = 20) -> list[tuple[str, np.ndarray]]:
    """Half flat grey at evenly spaced levels, half noise (per-pixel, and coarse blocks scaled up): images
    with no place in them, of an ordinary photo's size."""
    rng = np.random.default_rng(2026)
    height, width = JUNK_SIZE
    images = []
    for level in np.linspace(24, 232, count // 2).astype(np.uint8):
        images.append((f"grey-{level}", np.full((height, width, 3), level, np.uint8)))
    for i in range(count - count // 2):
        if i % 2 == 0:
            noise = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        else:
            blocks = rng.integers(0, 256, (height // 40, width // 40, 3), dtype=np.uint8)
            noise = np.repeat(np.repeat(blocks, 40, axis=0), 40, axis=1)
        images.append((f"noise-{i}", noise))
    return images


def candidates(api: VPR, descriptors: np.ndarray, city: str, k: int) -> list[list]:
    """Top-k predictions per query through the library's search (exact flat index)."""
    return api.searcher().search_descriptors(descriptors, SearchOptions(k=k, cities=(city,)))


def labelled(predictions: list[list], truth: list[tuple[float, float]], k: int) -> tuple[np.ndarray, np.ndarray]:
    """(distances queries × k, inf-padded; label = first candidate within 25 m, or k for none)."""
    distances = np.full((len(predictions), k), np.inf)
    labels = np.full(len(predictions), k)
    for q, (row, (lat, lng)) in enumerate(zip(predictions, truth)):
        distances[q, : len(row)] = [p.distance for p in row]
        near = [i for i, p in enumerate(row) if haversine_m(lat, lng, p.lat, p.lng) <= RADIUS_M]
        if near:
            labels[q] = near[0]
    return distances, labels


def scored(distances: np.ndarray, labels: np.ndarray, calibration: Calibration) -> dict:
    """Top-1 confidence (0-1, as served: rounded percent) before and after calibration, and the flags."""
    rows = [row[np.isfinite(row)] for row in distances]
    before = np.array([confidences(list(row))[0] / 100 for row in rows])
    after = np.array([confidences(list(row), calibration=calibration)[0] / 100 for row in rows])
    flagged = np.array([calibration.no_match(row) for row in rows])
    correct = labels == 0
    return {"before": before, "after": after, "correct": correct, "no_match": flagged}


def summary(name: str, s: dict, junk: dict | None) -> dict:
    row = {
        "set": name,
        "queries": len(s["correct"]),
        "top1_correct": float(s["correct"].mean()),
        "mean_confidence_before": float(s["before"].mean()),
        "mean_confidence_after": float(s["after"].mean()),
        "ece_before": expected_calibration_error(s["before"], s["correct"]),
        "ece_after": expected_calibration_error(s["after"], s["correct"]),
        "no_match_share": float(s["no_match"].mean()),
        "no_match_share_correct": float(s["no_match"][s["correct"]].mean()) if s["correct"].any() else None,
        "no_match_share_wrong": float(s["no_match"][~s["correct"]].mean()) if (~s["correct"]).any() else None,
    }
    row["ece_ratio"] = row["ece_after"] / row["ece_before"] if row["ece_before"] else None
    if junk is not None:
        row["junk_images"] = len(junk["no_match"])
        row["junk_no_match_share"] = float(junk["no_match"].mean())
        row["junk_top_confidence_before"] = float(junk["before"].mean())
        row["junk_top_confidence_after"] = float(junk["after"].mean())
    return row


def reliability(s: dict, bins: int = 10) -> dict:
    """Per bin of confidence: (mean confidence, accuracy, count), before and after."""
    out = {}
    for when in ("before", "after"):
        index = np.minimum((s[when] * bins).astype(int), bins - 1)
        out[when] = [
            (float(s[when][index == b].mean()), float(s["correct"][index == b].mean()), int((index == b).sum()))
            for b in range(bins)
            if (index == b).any()
        ]
    return out


def plot_reliability(curves: dict[str, dict], path: Path) -> None:
    import matplotlib  # noqa: PLC0415 - only this report needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(1, len(curves), figsize=(4 * len(curves), 4), dpi=100, squeeze=False)
    for ax, (name, curve) in zip(axes[0], curves.items()):
        ax.plot([0, 1], [0, 1], color="grey", linestyle=":", label="perfect")
        for when, style in (("before", "s--"), ("after", "o-")):
            points = curve[when]
            ax.plot([p[0] for p in points], [p[1] for p in points], style, markersize=4, label=when)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("top-1 confidence")
        ax.set_ylabel("top-1 correct (25 m)")
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def print_table(rows: list[dict]) -> None:
    print(
        f"\n{'set':<46} {'n':>4} {'top1':>6} {'conf0':>6} {'conf1':>6} {'ECE0':>6} {'ECE1':>6} {'ratio':>6}"
        f" {'flag':>6} {'junk':>6} {'jconf0':>6} {'jconf1':>6}"
    )
    for r in rows:
        junk = (
            f" {r['junk_no_match_share']:>6.2f} {r['junk_top_confidence_before']:>6.2f}"
            f" {r['junk_top_confidence_after']:>6.2f}"
            if "junk_no_match_share" in r
            else f" {'-':>6} {'-':>6} {'-':>6}"
        )
        ratio = f"{r['ece_ratio']:>6.2f}" if r["ece_ratio"] is not None else f"{'-':>6}"
        print(
            f"{r['set']:<46} {r['queries']:>4} {r['top1_correct']:>6.3f} {r['mean_confidence_before']:>6.2f}"
            f" {r['mean_confidence_after']:>6.2f} {r['ece_before']:>6.3f} {r['ece_after']:>6.3f} {ratio}"
            f" {r['no_match_share']:>6.2f}{junk}"
        )
    print(
        "conf0/ECE0 = today's softmax (T = 0.1, the baseline, same run); conf1/ECE1 = calibrated; ratio = "
        "ECE1/ECE0; flag = share of the queries flagged no_match; junk = share of the junk images flagged; "
        "jconf = their mean top-1 confidence (0-1)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, default=Path("var/bench"))
    parser.add_argument("--work", type=Path, default=Path("/tmp/vpr-calibration"), help="Store and caches.")
    parser.add_argument("--seed", type=int, default=7, help="Synthetic city seed (the demo cities use 0-2).")
    parser.add_argument("--panoramas", type=int, default=60)
    parser.add_argument("--queries", type=int, default=240)
    parser.add_argument("--night-fraction", type=float, default=0.5)
    parser.add_argument("--k", type=int, default=10, help="Candidates per query (the gateway's default k).")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--calibration",
        type=Path,
        default=Path("var/bench/calibration.json"),
        help=f"JSON to write into; {PACKAGED_CALIBRATIONS} ships it (none ships yet: see the README).",
    )
    parser.add_argument("--no-write", action="store_true", help="Fit and report without writing the JSON.")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    from vpr.embedding import Embedder
    from vpr.forward import build_forward
    from vpr.models import DEFAULT_MODEL, load_model
    from vpr.multiscale import DEFAULT_LONG_SIDES
    from vpr.synthetic import QueryDefaults, write_city

    args.work.mkdir(parents=True, exist_ok=True)
    model = load_model(DEFAULT_MODEL)
    forward = build_forward("onnxruntime", model, threads=args.threads, cache_dir=args.work / ".onnx-cache")
    embedder = Embedder(model, DEFAULT_LONG_SIDES, forward)  # the served default descriptor
    api = VPR(args.work / "store", progress=False, embedder=embedder)
    started = time.perf_counter()

    folder = args.work / f"{CITY}-seed{args.seed}-{args.panoramas}x{args.queries}"
    if not (folder / "queries.csv").exists():
        print(f"rendering synthetic {CITY!r} seed {args.seed}: {args.panoramas} panoramas, {args.queries} queries")
        write_city(
            CITY,
            folder,
            n_panoramas=args.panoramas,
            n_queries=args.queries,
            seed=args.seed,
            query_defaults=QueryDefaults(night_fraction=args.night_fraction),
            center=CITY_CENTRE,
        )
    city = f"{CITY}-seed{args.seed}"
    api.build(city, panoramas=folder / "panoramas.csv", pois=folder / "pois.csv")
    records = read_manifest(folder / "queries.csv", city)
    descriptors = cached_descriptors(embedder, [r.path for r in records], args.work, city)
    distances, labels = labelled(candidates(api, descriptors, city, args.k), [(r.lat, r.lng) for r in records], args.k)
    night = np.array([str(r.extra.get("night", "")).lower() in ("1", "true") for r in records])
    fitted_on = (
        f"synthetic city {CITY!r} seed {args.seed}: {args.panoramas} panoramas, {len(records)} queries "
        f"({int(night.sum())} at night), top {args.k}, label = first candidate within {RADIUS_M:g} m"
    )
    calibration = fit(distances, labels, fitted_on)
    print(
        f"model {embedder.model_id}: T = {calibration.temperature:.5f}, d0 = {calibration.no_match_distance:.5f} "
        f"({fitted_on})"
    )

    junk = junk_images()
    junk_descriptors = embedder.embed_pixels([pixels for _, pixels in junk])
    rows, curves = [], {}
    synthetic = scored(distances, labels, calibration)
    synthetic_junk = scored(
        *labelled(candidates(api, junk_descriptors, city, args.k), [(0, 0)] * len(junk), args.k), calibration
    )
    rows.append(summary(f"synthetic {city} (fit, in-sample)", synthetic, synthetic_junk))
    curves[f"synthetic seed {args.seed} (in-sample)"] = reliability(synthetic)
    pooled = {key: [] for key in synthetic}
    for database, queries in PAIRS:
        gp_city = f"gp-{database.replace('_', '-')}"
        api.build(gp_city, args.data / f"{database}.csv")
        q_records = read_manifest(args.data / f"{queries}.csv", gp_city)
        q_descriptors = cached_descriptors(embedder, [r.path for r in q_records], args.work, queries)
        s = scored(
            *labelled(candidates(api, q_descriptors, gp_city, args.k), [(r.lat, r.lng) for r in q_records], args.k),
            calibration,
        )
        j = scored(
            *labelled(candidates(api, junk_descriptors, gp_city, args.k), [(0, 0)] * len(junk), args.k),
            calibration,
        )
        rows.append(summary(f"GP {database} → {queries}", s, j))
        curves[f"GP {database} → {queries}"] = reliability(s)
        for key in pooled:
            pooled[key].append(s[key])
    pooled = {key: np.concatenate(value) for key, value in pooled.items()}
    rows.append(summary("GP, three pairs pooled", pooled, None))
    print_table(rows)
    print(f"{time.perf_counter() - started:.0f} s")

    args.out.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = args.out / f"calibrate_confidence-{stamp}.json"
    plot = args.out / f"calibrate_confidence-{stamp}-reliability.png"
    plot_reliability(curves, plot)
    out.write_text(
        json.dumps(
            {
                "model_id": embedder.model_id,
                "calibration": calibration.to_dict(),
                "k": args.k,
                "radius_m": RADIUS_M,
                "rows": rows,
                "reliability": curves,
                "junk": [name for name, _ in junk],
            },
            indent=2,
            ensure_ascii=False,
        )
    )
    if not args.no_write:
        table = json.loads(args.calibration.read_text()) if args.calibration.exists() else {}
        table[embedder.model_id] = calibration.to_dict()
        args.calibration.write_text(json.dumps(table, indent=2, ensure_ascii=False) + "\n")
        print(f"calibration for {embedder.model_id} written to {args.calibration}")
    print(f"written {out} and {plot}")


if __name__ == "__main__":
    main()
