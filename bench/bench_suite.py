"""The validation suite: what spatial verification measures on every condition, dumped once, so that
re-ranking rules are compared on the whole suite at once (offline, in numpy) instead of on one pair.

    .venv/bin/python bench/bench_suite.py dump [--conditions gp,gp-degraded,synthetic] [--out var/bench/suite]
                                               [--only NAME,...] [--geometries F,H]
    .venv/bin/python bench/bench_suite.py sweep|choose|table [--out var/bench/suite]
    .venv/bin/python bench/bench_suite.py seeds

`dump` searches each condition's queries through the served descriptor (multi-scale 320+512, the top 20
global candidates) and, for each candidate, records its global distance, position, the mutual matches
and the RANSAC inliers at each scale under the served fundamental matrix and the variants named (a
homography; stricter thresholds), and the cell counts. `sweep` replays exploratory rules over the dumps
(bench/rerank_rules.py); `choose` walks the overtake rule's grid and names the frozen choice (the best mean
R@1 among settings never below the global R@1 on any condition); `table` prints every condition with the
served settings, global beside re-ranked with bootstrap 95 % intervals and the shares of changed and held
first answers; `seeds` checks Gardens Point through VPR.evaluate itself at five RANSAC seeds.

Conditions: Gardens Point's three pairs (read from ../shared/data/gardens_point), each also with its
queries degraded in code (DEGRADATIONS), and the synthetic conditions of bench/suite_synthetic.py.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageFilter

sys.path.insert(0, str(Path(__file__).resolve().parent))

import suite_synthetic  # noqa: E402
from bench_gardens_point import DEFAULT_DATA, PAIRS  # noqa: E402
from rerank_rules import choose_overtake, load, sweep  # noqa: E402

from vpr.api import VPR  # noqa: E402
from vpr.images import decode_image  # noqa: E402
from vpr.rerank.reranker import fused_scores  # noqa: E402
from vpr.rerank.settings import MULTI_SCALE_SETTINGS, RerankSettings  # noqa: E402
from vpr.rerank.verification import _verify_one_scale  # noqa: E402

K = 20
RADIUS_M = 25.0


def resize_long(image: Image.Image, side: int, resample=Image.Resampling.BOX) -> Image.Image:
    """The image with its long side at `side`, aspect kept (a box filter: the degradations shrink)."""
    w, h = image.size
    scale = side / max(w, h)
    return image.resize((max(1, round(w * scale)), max(1, round(h * scale))), resample)


def _jpeg(image: Image.Image, quality: int) -> Image.Image:
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=quality)
    return Image.open(io.BytesIO(buffer.getvalue())).convert("RGB")


def _half(image: Image.Image, keep: str) -> Image.Image:
    w, h = image.size
    return image.crop((w // 2, 0, w, h) if keep == "right" else (0, 0, w // 2, h))


DEGRADATIONS = {
    "long64": lambda im: resize_long(im, 64),
    "long96": lambda im: resize_long(im, 96),
    "long128": lambda im: resize_long(im, 128),
    "long160": lambda im: resize_long(im, 160),
    "grey": lambda im: im.convert("L").convert("RGB"),
    "blur2": lambda im: im.filter(ImageFilter.GaussianBlur(2)),
    "jpeg20": lambda im: _jpeg(im, 20),
    "left-cut": lambda im: _half(im, "right"),  # the left half cut away
    "right-cut": lambda im: _half(im, "left"),
}


@dataclasses.dataclass
class Condition:
    name: str
    database_csv: Path
    queries_csv: Path
    city: str
    degrade: str | None = None  # a key of DEGRADATIONS, applied to every query
    panoramas: bool = False  # the database is panorama metadata, cut into crops by the build
    pois_csv: Path | None = None

    def build(self, api: VPR):
        """Publish the condition's gallery (panorama metadata is cut into crops by the build)."""
        if self.panoramas:
            return api.build(self.city, panoramas=self.database_csv, pois=self.pois_csv)
        return api.build(self.city, self.database_csv)


def gp_conditions(data: Path, degraded: bool) -> list[Condition]:
    out = []
    for db, q in PAIRS:
        names = list(DEGRADATIONS) if degraded else [None]
        for d in names:
            label = f"gp {db}→{q}" + (f" {d}" if d else "")
            out.append(Condition(label, data / f"{db}.csv", data / f"{q}.csv", db.replace("_", "-"), d))
    return out


def synthetic_conditions(out_dir: Path, queries: int) -> list[Condition]:
    """The synthetic city (day, night, viewpoint) and its repetitive style (bench/suite_synthetic.py)."""
    return [
        Condition(f"synthetic {c.name}", c.database_csv, c.queries_csv, c.city, panoramas=True, pois_csv=c.pois_csv)
        for c in suite_synthetic.conditions(out_dir, n_queries=queries)
    ]


def suite_conditions(
    wanted: set[str], data: Path, synthetic_dir: Path, synthetic_queries: int, degradations: set[str] | None = None
) -> list[Condition]:
    """The conditions of the named parts of the suite ("gp", "gp-degraded", "synthetic"), in that order;
    `degradations`: only these of DEGRADATIONS (None: all)."""
    conds = []
    if "gp" in wanted:
        conds += gp_conditions(data, degraded=False)
    if "gp-degraded" in wanted:
        conds += [c for c in gp_conditions(data, degraded=True) if degradations is None or c.degrade in degradations]
    if "synthetic" in wanted:
        conds += synthetic_conditions(synthetic_dir, synthetic_queries)
    return conds


def read_queries(csv_path: Path) -> list[tuple[str, float, float]]:
    base = csv_path.parent
    with open(csv_path, newline="") as handle:
        return [(str(base / r["path"]), float(r["lat"]), float(r["lng"])) for r in csv.DictReader(handle)]


def query_pixels(path: str, degrade: str | None) -> np.ndarray:
    if degrade is None:
        return decode_image(path).pixels
    return np.asarray(DEGRADATIONS[degrade](Image.fromarray(decode_image(path).pixels).convert("RGB")))


GEOMETRIES = {
    "F": {},  # the served settings
    "H": {"geometry": "homography", "threshold": 1.0, "extra_threshold": 0.6},
    # stricter variants (--geometries F,F03,F015,H2): the served threshold accepts most mutual matches
    "F03": {"threshold": 0.3, "extra_threshold": 0.2},
    "F015": {"threshold": 0.15, "extra_threshold": 0.1},
    "H2": {"geometry": "homography", "threshold": 2.0, "extra_threshold": 1.25},
}


def dump_condition(api: VPR, cond: Condition, out: Path, batch: int = 8, geometries=("F", "H")) -> Path:
    path = out / f"{cond.name.replace(' ', '_').replace('→', '-')}.npz"
    if path.exists():
        return path
    cond.build(api)
    api.prepare_rerank(cond.city)
    gallery = api.store.open(cond.city)
    reranker = api.reranker()
    cache = reranker.cache(cond.city)
    served = reranker.settings
    levels = {g: dataclasses.replace(served, **GEOMETRIES[g]).levels() for g in geometries}
    queries = read_queries(cond.queries_csv)
    rec: dict[str, list] = {"dist": [], "cand_ll": [], "truth": [], "qcells": [], "ccells": [], "matches": []}
    for g in geometries:
        rec[f"inl_{g}"] = []
    t0 = time.time()
    for start in range(0, len(queries), batch):
        chunk = queries[start : start + batch]
        pixels = [query_pixels(p, cond.degrade) for p, _, _ in chunk]
        descriptors, local = reranker.query_features(pixels)
        found = gallery.search(descriptors, K, api.embedder.model_id)
        for (qpath, lat, lng), row, qf in zip(chunk, found, local):
            positions = [p for _, p in row]
            items = gallery.items.items_at(positions)
            feats = cache.get_many([i["key"] for i in items], [i["path"] for i in items])
            rec["dist"].append([d for d, _ in row])
            rec["cand_ll"].append([(i["lat"], i["lng"]) for i in items])
            rec["truth"].append((lat, lng))
            qlev = [qf, *qf.levels]
            rec["qcells"].append([f.count for f in qlev])
            rec["ccells"].append([[f.count for f in (c, *c.levels)] for c in feats])
            matches = []
            for g, lv in levels.items():
                per_level = []
                for i, settings in enumerate(lv):
                    cands = [c if i == 0 else c.levels[i - 1] for c in feats]
                    inl, m = _verify_one_scale(qlev[i], cands, settings)
                    per_level.append(inl)
                    if g == "F":
                        matches.append(m)
                rec[f"inl_{g}"].append(per_level)
            rec["matches"].append(matches)
        print(f"  {cond.name}: {min(start + batch, len(queries))}/{len(queries)} {time.time() - t0:.0f}s", flush=True)
    arrays = {key: np.asarray(value, np.float64) for key, value in rec.items()}
    out.mkdir(parents=True, exist_ok=True)
    np.savez(path, name=cond.name, **arrays)
    return path


def table(paths: list[Path], settings: RerankSettings) -> list[dict]:
    """One row per condition: global and re-ranked R@1 with bootstrap intervals, the share of queries
    whose first answer re-ranking changed, and the share where the best-verified candidate was held
    back behind the global first (the overtake rule fell back)."""
    plain = dataclasses.replace(settings, overtake_ratio=1.0, overtake_margin=0.0)
    rows = []
    print(
        f"{'condition':<40} {'n':>4} {'global R@1 [95% CI]':>22} {'re-ranked R@1 [95% CI]':>24}"
        f" {'Δ':>6} {'changed':>8} {'held':>6}"
    )
    for path in paths:
        d = load(path)
        inl = d["inl_F"].sum(1)
        q = np.arange(len(inl))
        top = np.array([np.argmax(fused_scores(i, x, settings)) for i, x in zip(inl, d["dist"])])
        unhandicapped = np.array([np.argmax(fused_scores(i, x, plain)) for i, x in zip(inl, d["dist"])])
        g_hits, r_hits = d["correct"][:, 0], d["correct"][q, top]
        row = {
            "condition": d["name"],
            "queries": len(q),
            "global_r1": float(g_hits.mean()),
            "global_ci": suite_synthetic.bootstrap_ci(g_hits),
            "reranked_r1": float(r_hits.mean()),
            "reranked_ci": suite_synthetic.bootstrap_ci(r_hits),
            "changed": float((top != 0).mean()),
            "held": float(((unhandicapped != 0) & (top == 0)).mean()),
        }
        rows.append(row)
        gl, gh = row["global_ci"]
        rl, rh = row["reranked_ci"]
        print(
            f"{row['condition']:<40} {row['queries']:>4} {row['global_r1']:6.3f} [{gl:.3f}, {gh:.3f}]"
            f"   {row['reranked_r1']:6.3f} [{rl:.3f}, {rh:.3f}] {row['reranked_r1'] - row['global_r1']:+6.3f}"
            f" {row['changed']:8.1%} {row['held']:6.1%}"
        )
    return rows


def seeds(api: VPR, data: Path, settings: RerankSettings, count: int = 5) -> None:
    """Gardens Point R@1 through the product's own evaluation (VPR.evaluate, re-ranked) at `count` RANSAC
    seeds, per pair: the seed spread, and a check that the dump's replay agrees with the served path."""
    print(f"\n{'pair':<26} " + " ".join(f"{'seed ' + str(s):>7}" for s in range(count)) + f" {'mean':>7}")
    for db, q in PAIRS:
        city = db.replace("_", "-")
        api.build(city, data / f"{db}.csv")
        r1 = []
        for seed in range(count):
            api.rerank_settings = dataclasses.replace(settings, seed=seed)
            report = api.evaluate(data / f"{q}.csv", city=city, radius_m=RADIUS_M, k=K, rerank=True, rerank_k=K)
            r1.append(report["recall"]["R@1"])
        print(f"{db + ' → ' + q:<26} " + " ".join(f"{x:7.3f}" for x in r1) + f" {np.mean(r1):7.3f}", flush=True)
    api.rerank_settings = None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=("dump", "sweep", "choose", "table", "seeds"))
    parser.add_argument("--conditions", default="gp,gp-degraded,synthetic")
    parser.add_argument("--synthetic", type=Path, default=Path("var/bench/suite_synthetic"), help="Rendered here.")
    parser.add_argument("--synthetic-queries", type=int, default=200, help="Queries per synthetic condition.")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, default=Path("var/bench/suite"))
    parser.add_argument("--store", type=Path, default=Path("var/bench/suite_store"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--geometries", default="F,H", help="Verification variants dumped (keys of GEOMETRIES).")
    parser.add_argument("--only", default="", help="Dump only the conditions of these names (,).")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.mode == "dump":
        conds = suite_conditions(set(args.conditions.split(",")), args.data, args.synthetic, args.synthetic_queries)
        api = VPR(args.store, progress=False, engine="onnxruntime")
        if args.only:
            conds = [c for c in conds if c.name in args.only.split(",")]
        for cond in conds:
            path = dump_condition(api, cond, args.out, geometries=tuple(args.geometries.split(",")))
            print(f"dump {cond.name} -> {path}", flush=True)
    elif args.mode == "sweep":
        sweep(sorted(args.out.glob("*.npz")))
    elif args.mode == "seeds":
        seeds(VPR(args.store, progress=False, engine="onnxruntime"), args.data, MULTI_SCALE_SETTINGS)
    elif args.mode == "choose":
        choose_overtake(sorted(args.out.glob("*.npz")))
    else:
        table(sorted(args.out.glob("*.npz")), MULTI_SCALE_SETTINGS)


if __name__ == "__main__":
    main()
