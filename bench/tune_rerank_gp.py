"""Offline lever sweep for re-ranking on Gardens Point (settings are CHOSEN on day_left → night_right only).

    .venv/bin/python bench/tune_rerank_gp.py dump            # forward passes once, cached under var/tune/
    .venv/bin/python bench/tune_dump_globals.py 448,512 day_left day_right night_right  # + globals at 448/512
    .venv/bin/python bench/tune_rerank_gp.py sweep [--pair 1] # R@N of lever settings from the cached maps
    .venv/bin/python bench/tune_rerank_gp.py sweep --pair 1 --configs '[{"global": [320, 512]},
        {"global": [320, 512], "extra_scales": [], "also": [{"long_side": 320, "threshold": 0.4}]}]'

Config keys are RerankSettings fields plus "global" (long sides averaged for the global descriptor),
"qvariant" / "local_q" (query-side gamma or CLAHE for the global / local features) and "also" (further
single-scale settings whose inliers are added). The maps carry no levels, so only the first scale is
verified unless "also" names the others.

`dump` runs every image once per scale (full forward at 320 and 640 for global descriptors; block maps
captured by hooks), for night queries also with query-side gamma / CLAHE, and stores the global
descriptors and float16 block maps. `sweep` re-ranks the top-20 global candidates with vpr.rerank's own
verify() on LocalFeatures built by vpr.rerank.features_from_map (int8 storage, as the product stores them),
so the figures are those of the product path up to resizing (the bench re-measures the frozen choice).
Nothing here trains anything; the tuning pair is day_left → night_right only.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vpr.images import decode_image, resize_long_side
from vpr.models import load_model
from vpr.rerank import SINGLE_SCALE_SETTINGS, RerankSettings, features_from_map, normalize_illumination, verify

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gardens_point"
OUT = Path("var/tune")
FOLDERS = ("day_left", "day_right", "night_right")
PAIRS = [("day_right", "night_right"), ("day_left", "night_right"), ("day_left", "day_right")]
BLOCKS = (8, 10, 12)
GLOBAL_SIDES = (320, 640)  # full forward (global descriptor + block maps)
LOCAL_SIDES = (448, 512)  # partial forward to the last captured block (maps only)


def paths(folder: str) -> list[str]:
    with open(DATA / f"{folder}.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    return [str(DATA / r["path"]) for r in sorted(rows, key=lambda r: int(r["frame"]))]


@torch.inference_mode()
def forward(model, pixels: np.ndarray, side: int, full: bool):
    bb = model.backbone
    x = model.preprocess(
        torch.from_numpy(np.ascontiguousarray(resize_long_side(pixels, side)))[None].permute(0, 3, 1, 2).contiguous()
    )
    maps = {}
    if full:
        hooks = [bb._blocks[b].register_forward_hook(lambda _m, _i, o, b=b: maps.__setitem__(b, o[0])) for b in BLOCKS]
        try:
            d = model(x)[0].float()
        finally:
            for h in hooks:
                h.remove()
        return d, maps
    x = bb._swish(bb._bn0(bb._conv_stem(x)))
    for i, block in enumerate(list(bb._blocks)[: max(BLOCKS) + 1]):
        x = block(x)
        if i in BLOCKS:
            maps[i] = x[0]
    return None, maps


def dump(args) -> None:
    torch.set_num_threads(args.threads)
    model = load_model().eval()
    OUT.mkdir(parents=True, exist_ok=True)
    for folder in FOLDERS:
        variants = [None] + (["gamma", "clahe"] if folder.startswith("night") else [])
        for variant in variants:
            name = folder + (f"-{variant}" if variant else "")
            target = OUT / f"{name}.pt"
            if target.exists():
                continue
            started = time.time()
            out = {"paths": paths(folder), "global": {}, "maps": {}}
            for i, p in enumerate(out["paths"]):
                pixels = normalize_illumination(decode_image(p).pixels, variant)
                for side in GLOBAL_SIDES + LOCAL_SIDES:
                    d, maps = forward(model, pixels, side, side in GLOBAL_SIDES)
                    if d is not None:
                        out["global"].setdefault(side, []).append(d)
                    for b, m in maps.items():
                        out["maps"].setdefault((side, b), []).append(m.half().clone())
                if i % 50 == 0:
                    print(name, i, f"{time.time() - started:.0f}s", flush=True)
            out["global"] = {s: torch.stack(v) for s, v in out["global"].items()}
            torch.save(out, target)
            print("wrote", target, f"{time.time() - started:.0f}s", flush=True)


# ---- sweep ------------------------------------------------------------------------------------
_LOADED: dict[str, dict] = {}


def load(name: str) -> dict:
    if name not in _LOADED:
        _LOADED[name] = torch.load(OUT / f"{name}.pt", weights_only=False)
    return _LOADED[name]


def global_desc(name: str, sides: tuple[int, ...]) -> torch.Tensor:
    g = load(name)["global"]
    return F.normalize(sum(g[s] for s in sides), dim=1)


def recall(first: np.ndarray) -> dict:
    return {f"R@{n}": float(np.mean((first >= 1) & (first <= n))) for n in (1, 5, 10, 20)}


def first_positive(ranked: np.ndarray, qframes: np.ndarray) -> np.ndarray:
    ok = np.abs(ranked - qframes[:, None]) <= 2
    return np.where(ok.any(1), ok.argmax(1) + 1, 0)


_FEATURES: dict[tuple, list] = {}


def local_features(name: str, side: int, s: RerankSettings) -> list:
    key = (name, side, s.block, s.max_keypoints, s.storage, s.transform)
    if key not in _FEATURES:
        maps = load(name)["maps"][(side, s.block)]
        stride = 2 ** (4 if s.block <= 10 else 5)
        _FEATURES[key] = [features_from_map(m.float(), stride, s.max_keypoints, s.storage, s.transform) for m in maps]
    return _FEATURES[key]


def evaluate(
    db: str,
    q: str,
    s: RerankSettings | None,
    qvariant: str | None = None,
    global_sides: tuple[int, ...] = (320,),
    local_qvariant: str | None = "same",
    k: int = 20,
    query_sides: tuple[int, ...] | None = None,
    also: list[RerankSettings] = (),
) -> dict:
    qname = q + (f"-{qvariant}" if qvariant else "")
    gd, gq = global_desc(db, global_sides), global_desc(qname, query_sides or global_sides)
    sim = gq @ gd.T
    top = torch.topk(sim, k, dim=1)
    cand, cs = top.indices.numpy(), top.values.numpy().astype(np.float64)
    qframes = np.arange(len(gq))
    base = first_positive(cand, qframes)
    row = {"base": recall(base)}
    if s is None:
        return row
    lq_name = qname if local_qvariant == "same" else q + (f"-{local_qvariant}" if local_qvariant else "")
    side = s.long_side
    fd, fq = local_features(db, side, s), local_features(lq_name, side, s)
    extra = [(a, local_features(db, a.long_side, a), local_features(lq_name, a.long_side, a)) for a in also]
    ranked = np.zeros_like(cand)
    started = time.perf_counter()
    for i in range(len(cand)):
        inliers, _ = verify(fq[i], [fd[j] for j in cand[i]], s)
        for a, ad, aq in extra:  # inliers of further local settings (e.g. another scale) are added
            inliers = inliers + verify(aq[i], [ad[j] for j in cand[i]], a)[0]
        scores = inliers + s.fusion_weight * cs[i]
        ranked[i] = cand[i][np.argsort(-scores, kind="stable")]
    row["verify_ms"] = 1000 * (time.perf_counter() - started) / len(cand)
    row["rerank"] = recall(first_positive(ranked, qframes))
    exact = ranked[:, 0] == qframes
    row["exact_R@1"] = float(exact.mean())
    return row


def fmt(label: str, row: dict) -> str:
    b = row["base"]
    r = row.get("rerank", {})
    tail = (
        (
            f" | rr R@1 {r['R@1']:.3f} R@5 {r['R@5']:.3f} R@20 {r['R@20']:.3f} same-frame@1 {row['exact_R@1']:.3f}"
            f" {row['verify_ms']:.0f}ms"
        )
        if r
        else ""
    )
    return f"{label:<58} base R@1 {b['R@1']:.3f} R@20 {b['R@20']:.3f}{tail}"


def sweep(args) -> None:
    torch.set_num_threads(args.threads)
    pairs = [PAIRS[int(i)] for i in args.pair.split(",")]
    D = SINGLE_SCALE_SETTINGS
    configs = json.loads(args.configs) if args.configs else None
    for db, q in pairs:
        print(f"== {db} -> {q}", flush=True)
        if configs is None:
            for gs, qs in [((320,), None), ((640,), None), ((320, 640), None), ((320,), (320, 640)), ((320,), (640,))]:
                for qv in [None, "gamma", "clahe"] if q.startswith("night") else [None]:
                    print(
                        fmt(f"global db {gs} q {qs or gs} q={qv}", evaluate(db, q, None, qv, gs, query_sides=qs)),
                        flush=True,
                    )
            continue
        for c in configs:
            c = dict(c)
            qv, gs, lqv = c.pop("qvariant", None), tuple(c.pop("global", [320])), c.pop("local_q", "same")
            qs = tuple(c.pop("global_q")) if "global_q" in c else None
            also = [dataclasses.replace(D, **a) for a in c.pop("also", [])]
            s = dataclasses.replace(D, **c)
            print(
                fmt(
                    f"{json.dumps(c)} q={qv}/{lqv} g={gs}/{qs} +{len(also)}",
                    evaluate(db, q, s, qv, gs, lqv, query_sides=qs, also=also),
                ),
                flush=True,
            )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("what", choices=("dump", "sweep"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--pair", default="1")
    parser.add_argument(
        "--configs", default=None, help="JSON list of RerankSettings overrides (+ qvariant, global, local_q)"
    )
    args = parser.parse_args()
    dump(args) if args.what == "dump" else sweep(args)


if __name__ == "__main__":
    main()
