"""Confidence calibration chosen on one set of conditions and reported on another (issue 13, item 9).

    .venv/bin/python bench/calibration_suite.py dump [--conditions synthetic,gp,gp-degraded] [--out DIR]
    .venv/bin/python bench/calibration_suite.py report [--out DIR] [--write]

`dump` searches every condition of the validation suite (bench/bench_suite.py: the synthetic conditions of
bench/suite_synthetic.py and Gardens Point's three pairs, plain and degraded) through the served descriptor
(multi-scale 320+512 in ONNX Runtime) for the gateway's default top 10, and records per query the candidates'
distances and which of them lie within 25 m of the truth. Twenty junk images (flat grey and noise) are searched against every gallery as queries with no true match.

`report` fits each calibration model (vpr.calibration) on the synthetic conditions alone and reports on Gardens
Point, which the fit never sees: the expected calibration error (10 bins) of the top-1 confidence against
"top-1 within 25 m", before (the uncalibrated softmax, measured in the same run) and after; the share of real
queries flagged no_match, split by whether the top-1 was right; and the share of junk flagged. It writes a
reliability plot beside the JSON. `--write` puts the chosen fit into vpr/calibration.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_gardens_point import DEFAULT_DATA  # noqa: E402
from bench_suite import Condition, query_pixels, read_queries, suite_conditions  # noqa: E402

from vpr.api import VPR  # noqa: E402
from vpr.calibration import PACKAGED_CALIBRATIONS, Calibration, expected_calibration_error, fit  # noqa: E402
from vpr.geo import haversine_m  # noqa: E402
from vpr.search import SearchOptions, confidences  # noqa: E402

K = 10  # the gateway's default k
RADIUS_M = 25.0


def file_name(name: str) -> str:
    return name.replace(" ", "_").replace("→", "-") + ".npz"


def dump_condition(api: VPR, cond: Condition, out: Path, junk: list[np.ndarray], batch: int = 16) -> Path:
    """distances (queries × K, inf-padded), correct (queries × K), junk (per query: a junk image)."""
    path = out / file_name(cond.name)
    if path.exists():
        return path
    cond.build(api)
    searcher = api.searcher()
    options = SearchOptions(k=K, cities=(cond.city,))
    queries = read_queries(cond.queries_csv)
    distances, correct = [], []
    started = time.time()
    for start in range(0, len(queries) + len(junk), batch):
        chunk = list(range(start, min(start + batch, len(queries) + len(junk))))
        pixels = [
            query_pixels(queries[i][0], cond.degrade) if i < len(queries) else junk[i - len(queries)] for i in chunk
        ]
        for i, row in zip(chunk, searcher.search_descriptors(api.embedder.embed_pixels(pixels), options)):
            d = np.full(K, np.inf)
            d[: len(row)] = [p.distance for p in row]
            c = np.zeros(K, bool)
            if i < len(queries):
                _, lat, lng = queries[i]
                c[: len(row)] = [haversine_m(lat, lng, p.lat, p.lng) <= RADIUS_M for p in row]
            distances.append(d)
            correct.append(c)
        print(f"  {cond.name}: {chunk[-1] + 1}/{len(queries) + len(junk)} {time.time() - started:.0f}s", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    is_junk = np.arange(len(distances)) >= len(queries)
    np.savez(
        path,
        name=cond.name,
        model_id=api.embedder.model_id,
        distances=np.array(distances),
        correct=np.array(correct),
        junk=is_junk,
    )
    return path


def load(paths: list[Path]) -> list[dict]:
    out = []
    for path in paths:
        with np.load(path) as z:
            out.append(
                {
                    key: z[key] if z[key].ndim else str(z[key])
                    for key in ("name", "model_id", "distances", "correct", "junk")
                }
            )
    return out


def junk_images(count: int = 20, size: tuple[int, int] = (480, 640)) -> list[np.ndarray]:
    """Half flat grey at evenly spaced levels, half noise (per-pixel, and coarse blocks scaled up): images
    of no place, of an ordinary photo's size."""
    rng = np.random.default_rng(2026)
    height, width = size
    images = [
        np.full((height, width, 3), level, np.uint8) for level in np.linspace(24, 232, count // 2).astype(np.uint8)
    ]
    for i in range(count - count // 2):
        if i % 2 == 0:
            images.append(rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
        else:
            blocks = rng.integers(0, 256, (height // 40, width // 40, 3), dtype=np.uint8)
            images.append(np.repeat(np.repeat(blocks, 40, axis=0), 40, axis=1))
    return images


def top1_confidences(distances: np.ndarray, calibration: Calibration | None) -> np.ndarray:
    """As served (vpr.search.confidences: a rounded percent), 0-1, of each query's first candidate."""
    return np.array([confidences(list(row[np.isfinite(row)]), calibration=calibration)[0] / 100 for row in distances])


def scored(s: dict, calibration: Calibration) -> dict:
    real = ~s["junk"]
    d, right = s["distances"][real], s["correct"][real, 0]
    before, after = top1_confidences(d, None), top1_confidences(d, calibration)
    flagged = np.array([calibration.no_match(row[np.isfinite(row)]) for row in d])
    junk_flagged = np.array([calibration.no_match(row[np.isfinite(row)]) for row in s["distances"][s["junk"]]])
    return {
        "set": s["name"],
        "queries": int(real.sum()),
        "top1_correct": float(right.mean()),
        "ece_before": expected_calibration_error(before, right),
        "ece_after": expected_calibration_error(after, right),
        "mean_confidence_before": float(before.mean()),
        "mean_confidence_after": float(after.mean()),
        "flagged_right": float(flagged[right].mean()) if right.any() else None,
        "flagged_wrong": float(flagged[~right].mean()) if (~right).any() else None,
        "junk_flagged": float(junk_flagged.mean()),
        "junk_confidence_after": float(top1_confidences(s["distances"][s["junk"]], calibration).mean()),
        "reliability": {"before": reliability(before, right), "after": reliability(after, right)},
    }


def reliability(confidence: np.ndarray, correct: np.ndarray, bins: int = 10) -> list[tuple[float, float, int]]:
    """Per non-empty bin of confidence: (mean confidence, accuracy, count)."""
    index = np.minimum((confidence * bins).astype(int), bins - 1)
    return [
        (float(confidence[index == b].mean()), float(correct[index == b].mean()), int((index == b).sum()))
        for b in range(bins)
        if (index == b).any()
    ]


def plot_reliability(rows: list[dict], path: Path) -> None:
    import matplotlib  # noqa: PLC0415 - only this report needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(1, len(rows), figsize=(3.6 * len(rows), 3.8), dpi=100, squeeze=False)
    for ax, row in zip(axes[0], rows):
        ax.plot([0, 1], [0, 1], color="grey", linestyle=":", label="perfect")
        for when, style in (("before", "s--"), ("after", "o-")):
            points = row["reliability"][when]
            ax.plot([p[0] for p in points], [p[1] for p in points], style, markersize=4, label=when)
        ax.set(xlim=(0, 1), ylim=(0, 1.02), xlabel="top-1 confidence", ylabel="top-1 within 25 m")
        ax.set_title(row["set"], fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def report(sets: list[dict], out: Path, model_id: str, write: bool) -> None:
    """Fit on the synthetic conditions, report on every condition (Gardens Point held out)."""
    fit_sets = [s for s in sets if s["name"].startswith("synthetic")]
    held_out = [s for s in sets if not s["name"].startswith("synthetic")]
    if not fit_sets or not held_out:
        raise SystemExit(f"report needs synthetic and Gardens Point dumps under {out}: run dump first")
    pooled = {key: np.concatenate([s[key] for s in fit_sets]) for key in ("distances", "correct", "junk")}
    fitted_on = (
        f"bench/calibration_suite.py: {', '.join(s['name'] for s in fit_sets)} ({len(pooled['junk'])} queries "
        f"with {int(pooled['junk'].sum())} junk images), top {K}, correct = within {RADIUS_M:g} m"
    )
    calibration = fit(pooled["distances"], pooled["correct"], pooled["junk"], fitted_on)
    print(
        f"model {model_id}: p = sigmoid({calibration.intercept:.3f} {calibration.distance_weight:+.3f}·d "
        f"{calibration.gap_weight:+.3f}·(d_ref − d)), d0 = {calibration.no_match_distance:.3f}"
    )
    rows = [scored(s, calibration) for s in [*fit_sets, *held_out]]
    gp_plain = [s for s in held_out if len(s["name"].split()) == 2]
    pooled_gp = {key: np.concatenate([s[key] for s in gp_plain]) for key in ("distances", "correct", "junk")}
    rows.append(scored({**pooled_gp, "name": "gp, three pairs pooled"}, calibration))
    print(
        f"\n{'set':<36} {'n':>4} {'top1':>5} {'ECE0':>6} {'ECE1':>6} {'conf0':>6} {'conf1':>6}"
        f" {'flag+':>6} {'flag-':>6} {'junk':>5}"
    )
    for r in rows:
        flags = "".join(
            f" {x:>6.2f}" if x is not None else f" {'-':>6}" for x in (r["flagged_right"], r["flagged_wrong"])
        )
        print(
            f"{r['set']:<36} {r['queries']:>4} {r['top1_correct']:>5.2f} {r['ece_before']:>6.3f} {r['ece_after']:>6.3f}"
            f" {r['mean_confidence_before']:>6.2f} {r['mean_confidence_after']:>6.2f}{flags} {r['junk_flagged']:>5.2f}"
        )
    print(
        "ECE0/conf0 = the uncalibrated softmax (the baseline, same run), ECE1/conf1 = calibrated; flag+/flag- = "
        "share flagged no_match among queries whose top-1 is right/wrong; junk = share of the 20 junk images "
        "flagged. The fit saw only the synthetic rows."
    )
    out.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    plot = out / f"calibration-{stamp}-reliability.png"
    plot_reliability([r for r in rows if r["set"] in {s["name"] for s in gp_plain} | {"gp, three pairs pooled"}], plot)
    (out / f"calibration-{stamp}.json").write_text(
        json.dumps({"model_id": model_id, "calibration": calibration.to_dict(), "rows": rows}, indent=1)
    )
    print(f"written {plot} and {out / f'calibration-{stamp}.json'}")
    if write:
        table = json.loads(PACKAGED_CALIBRATIONS.read_text()) if PACKAGED_CALIBRATIONS.exists() else {}
        table[model_id] = calibration.to_dict()
        PACKAGED_CALIBRATIONS.write_text(json.dumps(table, indent=2, ensure_ascii=False) + "\n")
        print(f"calibration for {model_id} written to {PACKAGED_CALIBRATIONS}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=("dump", "report"))
    parser.add_argument("--conditions", default="synthetic,gp,gp-degraded")
    parser.add_argument("--degradations", default="", help="Only these of bench_suite.DEGRADATIONS (,).")
    parser.add_argument("--synthetic", type=Path, default=Path("var/bench/suite_synthetic"), help="Rendered here.")
    parser.add_argument("--synthetic-queries", type=int, default=200)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, default=Path("var/bench/calibration_suite"))
    parser.add_argument("--store", type=Path, default=Path("var/bench/suite_store"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--write", action="store_true", help="Write the chosen fit into vpr/calibration.json.")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.mode == "dump":
        only = set(args.degradations.split(",")) if args.degradations else None
        conds = suite_conditions(
            set(args.conditions.split(",")), args.data, args.synthetic, args.synthetic_queries, only
        )
        api = VPR(args.store, progress=False, engine="onnxruntime")
        junk = junk_images()
        for cond in conds:
            print(f"dump {cond.name} -> {dump_condition(api, cond, args.out, junk)}", flush=True)
    else:
        sets = load(sorted(args.out.glob("*.npz")))
        model_ids = {s["model_id"] for s in sets}
        if len(model_ids) != 1:
            raise SystemExit(f"the dumps under {args.out} come from several models: {sorted(model_ids)}")
        report(sets, args.out, model_ids.pop(), args.write)


if __name__ == "__main__":
    main()
