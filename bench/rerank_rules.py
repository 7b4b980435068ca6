"""Re-ranking rules replayed over bench/bench_suite.py's dumps: R@1 per condition for each rule."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from vpr.geo import haversine_m
from vpr.rerank.reranker import fused_scores
from vpr.rerank.settings import MULTI_SCALE_SETTINGS

RADIUS_M = 25.0


def load(path: Path) -> dict:
    z = np.load(path)
    d = {key: z[key] for key in z.files}
    d["name"] = str(z["name"])
    truth, cand = d["truth"], d["cand_ll"]
    d["correct"] = haversine_m(truth[:, None, 0], truth[:, None, 1], cand[..., 0], cand[..., 1]) <= RADIUS_M
    d["sep"] = haversine_m(cand[:, :, None, 0], cand[:, :, None, 1], cand[:, None, :, 0], cand[:, None, :, 1])
    return d


def top1_overtake(d, geometry="F", ratio=1.5, margin=0.0):
    """The library's fused score (vpr.rerank.reranker.fused_scores) with these overtake settings."""
    settings = dataclasses.replace(MULTI_SCALE_SETTINGS, overtake_ratio=ratio, overtake_margin=margin)
    inl = d[f"inl_{geometry}"].sum(1)
    return np.array([np.argmax(fused_scores(i, dist, settings)) for i, dist in zip(inl, d["dist"])])


def top1_distinct(d, geometry="F", weight=1.0, delta=5.0, exclude_m=RADIUS_M):
    """Fused score; fall back to the global first when the winner does not beat the best candidate at a
    distinct place (farther than exclude_m) by delta."""
    inl = d[f"inl_{geometry}"].sum(1)
    score = inl + weight * (1 - d["dist"] / 2)
    best = np.argmax(score, 1)
    q = np.arange(len(best))
    far = d["sep"][q, best] > exclude_m  # Q, K
    second = np.where(far, score, -np.inf).max(1)
    keep = score[q, best] - second >= delta
    return np.where(keep, best, 0)


def top1_norm(d, geometry="F", weight=1.0, by="matches", floor=16.0):
    inl = d[f"inl_{geometry}"].sum(1)
    if by == "matches":
        m = d["matches"].sum(1)
    else:
        m = np.sqrt(d["qcells"][:, None, 0] * d["ccells"][..., 0])
    score = inl / np.maximum(m, floor) + weight * (1 - d["dist"] / 2)
    return np.argmax(score, 1)


def top1_standout(d, geometry="F", z_min=2.0, fallback=None):
    """The plain fused winner where its inliers stand out among the query's candidates (standard score
    ≥ z_min, as vpr.sequence.verification_bonus measures it), else `fallback` (overtake settings
    (ratio, margin)) or the global first."""
    inl = d[f"inl_{geometry}"].sum(1).astype(np.float64)
    fused = np.argmax(inl + (1 - d["dist"] / 2), 1)
    std = inl.std(1, keepdims=True)
    z = np.where(std > 1e-9, (inl - inl.mean(1, keepdims=True)) / np.where(std > 1e-9, std, 1.0), 0.0)
    q = np.arange(len(fused))
    base = np.zeros(len(fused), int) if fallback is None else top1_overtake(d, geometry, *fallback)
    return np.where(z[q, fused] >= z_min, fused, base)


def evaluate(d, top1) -> dict:
    q = np.arange(len(top1))
    return {
        "r1": float(d["correct"][q, top1].mean()),
        "changed": float((top1 != 0).mean()),
    }


def rules(geometries=("F", "H")) -> dict:
    out = {"global": lambda d: np.zeros(len(d["dist"]), int)}
    for g in geometries:
        for ratio in (1.0, 1.25, 1.5, 2.0):
            for plus in (0, 3, 6, 10):
                out[f"overtake {g} x{ratio} +{plus}"] = lambda d, g=g, r=ratio, p=plus: top1_overtake(d, g, r, p)
        for delta in (2, 5, 10):
            out[f"distinct {g} d{delta}"] = lambda d, g=g, x=delta: top1_distinct(d, g, delta=x)
        for z_min in (1.5, 2.0, 2.5, 3.0, 3.5):
            out[f"standout {g} z{z_min}"] = lambda d, g=g, z=z_min: top1_standout(d, g, z)
            out[f"standout {g} z{z_min} else x1.1+6"] = lambda d, g=g, z=z_min: top1_standout(d, g, z, (1.1, 6.0))
        for by in ("matches", "cells"):
            for w in (0.5, 1.0, 2.0):
                out[f"norm {g} {by} w{w}"] = lambda d, g=g, b=by, w=w: top1_norm(d, g, w, b)
    return out


def sweep(paths: list[Path]) -> None:
    data = [load(p) for p in paths]
    dumped = [g for g in ("F", "H") if all(f"inl_{g}" in d for d in data)]
    table = {name: [evaluate(d, rule(d)) for d in data] for name, rule in rules(dumped).items()}
    glob = np.array([r["r1"] for r in table["global"]])
    print(f"{'rule':<28} {'mean':>6} {'min Δ':>6} {'#<glob':>6} " + " ".join(f"{d['name'][-14:]:>14}" for d in data))
    ranked = sorted(table.items(), key=lambda kv: -np.mean([r["r1"] for r in kv[1]]))
    for name, rows in ranked:
        r1 = np.array([r["r1"] for r in rows])
        delta = r1 - glob
        print(
            f"{name:<28} {r1.mean():6.3f} {delta.min():+6.3f} {int((delta < -1e-9).sum()):>6} "
            + " ".join(f"{x:14.3f}" for x in r1)
        )


OVERTAKE_RATIOS = (1.0, 1.05, 1.1, 1.25)
OVERTAKE_MARGINS = (0, 2, 4, 6, 8, 10, 12)


def choose_overtake(paths: list[Path]) -> tuple[float, float]:
    """The frozen rule's choice: over the grid, the overtake settings with the best mean R@1 over every
    condition among those whose re-ranked R@1 is never below the global R@1 on any condition; ties go
    to the smaller handicap (the grid is walked smallest first)."""
    data = [load(p) for p in paths]
    glob = np.array([d["correct"][:, 0].mean() for d in data])
    best, chosen = -1.0, None
    print(f"\n{'ratio':>6} {'margin':>6} {'mean R@1':>9} {'min Δ':>7} {'worst condition'}")
    for ratio in OVERTAKE_RATIOS:
        for margin in OVERTAKE_MARGINS:
            r1 = np.array([evaluate(d, top1_overtake(d, "F", ratio, margin))["r1"] for d in data])
            delta = r1 - glob
            print(
                f"{ratio:6.2f} {margin:6d} {r1.mean():9.3f} {delta.min():+7.3f} {data[int(np.argmin(delta))]['name']}"
            )
            if delta.min() >= 0 and r1.mean() > best + 1e-12:
                best, chosen = float(r1.mean()), (ratio, float(margin))
    print(
        f"chosen: overtake_ratio {chosen[0]}, overtake_margin {chosen[1]} (mean R@1 {best:.3f})" if chosen else "none"
    )
    return chosen
