"""The compact space and its IVF-PQ codes, chosen by measurement (issue 12, item 2): for each projection of
the served descriptor and each way of coding it, the 10-recall@10 of distractor copies among N crops at
each number of lists probed and of candidates re-scored exactly, beside the time each costs, against brute
force in that space over the same rows in the same run.

    .venv/bin/python bench/bench_quantiser.py [--size 100000] [--whitenings 1,0.5,0.25,0]
                                              [--codes pq64,opq64] [--cache var/bench/projection]
                                              [--out var/bench/quantiser]

The city is bench_scale.py's: Gardens Point's day_right frames among N − 200 distractors of
bench/distractors.py's generator, and its 200 queries copied from distractors at a real query's distance
from its match. Spaces, each 768-d and fitted as `vpr compact` fits it (on the training cities): PCA with
each component divided by its eigenvalue to the power w / 2, for each fraction w of a whitening (0: plain
PCA, 1: whitening). Codes: `pq<B>`, B bytes of 8-bit PQ of the residuals (new_index's sub-quantisers), alone
or after an OPQ rotation (faiss's OPQMatrix) for `opq<B>`, or `pqx<B>`, the same PQ of the rows themselves
(no residuals, so no per-list table: faiss's IVF-PQ of residuals holds lists × 2^8 × sub-quantisers floats
precomputed), with the lists new_index gives a city of N. Each
(nprobe, re-scored × k) cell's time is faiss's search at that nprobe plus the exact re-scoring of that many
candidates, one query at a time, one thread.
Prints one table per space and code, and the cheapest cell that reaches 0.90 and 0.95; writes JSON and a
plot of recall against time under --out.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_gardens_point import DEFAULT_DATA  # noqa: E402
from bench_projection import Unprojected  # noqa: E402
from bench_scale import Space, city_rows, compact_fit_rows, distractor_copies, inputs  # noqa: E402

from vpr.gallery.index import exact_distances, new_index, training_rows  # noqa: E402
from vpr.models import load_model  # noqa: E402
from vpr.models.projection import fit_pca  # noqa: E402
from vpr.training.compact import COMPACT_DIM  # noqa: E402

NPROBES = (4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048)
RESCORED = (8, 16, 32, 64, 128, 256, 512)  # × k candidates re-scored
K = 10
TARGETS = (0.90, 0.95)


def spaces(fit: np.ndarray, whitenings: list[str]) -> dict[str, Space]:
    """The projections, by the fraction of a whitening (fit_pca), fitted on `fit` as `vpr compact` fits them."""
    fractions = [float(w) for w in whitenings]
    return {f"whiten-{w:g}": Space(f"whiten-{w:g}", fit_pca(fit, COMPACT_DIM, w)) for w in fractions}


def coded(code: str, count: int, dim: int) -> faiss.Index:
    """An untrained index of `code` for a city of `count` rows: new_index's IVF-PQ of `pq<bytes>`, or the
    same behind an OPQ rotation for `opq<bytes>`."""
    found = re.fullmatch(r"(o?)pq(x?)([1-9][0-9]*)", code)
    if found is None:
        raise SystemExit(
            f"unknown code {code!r}; allowed: pq<bytes>, pqx<bytes> or opq<bytes>, such as pq64, pqx64 or opq64"
        )
    rotated, raw, size = found[1] == "o", found[2] == "x", int(found[3])
    index = new_index("ivf-pq", count, dim, pq_bytes=size, pq_residual=not raw)
    # the rotation's blocks are the code's sub-quantisers, which new_index may make fewer than `size`
    return faiss.IndexPreTransform(faiss.OPQMatrix(dim, index.pq.M), index) if rotated else index


def ivf_of(index: faiss.Index) -> faiss.IndexIVF:
    return faiss.extract_index_ivf(index)


def grid(index: faiss.Index, rows: np.ndarray, queries: np.ndarray, exact: np.ndarray) -> list[dict]:
    """Every (nprobe, re-scored) cell: 10-recall@10 after re-scoring, and the ms per query of each step."""
    cells = []
    ivf = ivf_of(index)
    for nprobe in NPROBES:
        if nprobe > ivf.nlist:
            continue
        ivf.nprobe = nprobe
        fetched = K * max(RESCORED)
        began = time.perf_counter()
        candidates = np.concatenate([index.search(q[None], fetched)[1] for q in queries])
        search_ms = 1e3 * (time.perf_counter() - began) / len(queries)
        for rescored in RESCORED:
            head = candidates[:, : K * rescored]
            began = time.perf_counter()
            for q, query in enumerate(queries):
                distances = exact_distances(query[None], head[q : q + 1], lambda p: rows[p])
                np.argsort(distances[0])[:K]
            rescore_ms = 1e3 * (time.perf_counter() - began) / len(queries)
            distances = exact_distances(queries, head, lambda p: rows[p])
            top = np.take_along_axis(head, np.argsort(distances, axis=1)[:, :K], axis=1)
            recall = np.mean([len(set(t) & set(e)) / K for t, e in zip(top.tolist(), exact.tolist())])
            first = np.mean(top[:, 0] == exact[:, 0])
            cells.append(
                {
                    "nprobe": nprobe,
                    "rescored": rescored,
                    "10_recall@10": float(recall),
                    "1_recall@1": float(first),
                    "search_ms": search_ms,
                    "rescore_ms": rescore_ms,
                    "ms": search_ms + rescore_ms,
                }
            )
    return cells


def cheapest(cells: list[dict], target: float) -> dict | None:
    reaching = [cell for cell in cells if cell["10_recall@10"] >= target]
    return min(reaching, key=lambda cell: cell["ms"]) if reaching else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=100_000)
    parser.add_argument("--whitenings", default="1,0.5,0.25,0", help="Fractions of a whitening (fit_pca).")
    parser.add_argument("--codes", default="pq64,opq64")
    parser.add_argument("--cache", type=Path, default=Path("var/bench/projection"))
    parser.add_argument("--out", type=Path, default=Path("var/bench/quantiser"))
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    _, generator, match, frames, _, _, _ = inputs(args.cache, args.data, "served")
    unprojected = Unprojected(load_model(), args.cache / "unprojected.npz")
    chosen = spaces(compact_fit_rows(unprojected, args.cache), args.whitenings.split(","))
    distractors = args.size - len(frames)
    copies = distractor_copies(generator, match, args.size, distractors)
    stored = {name: [] for name in chosen}
    for rows in city_rows(generator, distractors, frames):
        for name, space in chosen.items():
            stored[name].append(space.stored(rows))
    report = {"date": time.strftime("%Y-%m-%d"), "size": args.size, "results": []}
    for name, space in chosen.items():
        rows = np.ascontiguousarray(np.concatenate(stored.pop(name)))
        queries = space.stored(copies)
        faiss.omp_set_num_threads(2)
        exact = faiss.knn(queries, rows, K)[1]
        for code in args.codes.split(","):
            began = time.monotonic()
            index = coded(code, len(rows), rows.shape[1])
            sample = np.random.default_rng(0).choice(len(rows), training_rows(ivf_of(index), len(rows)), replace=False)
            index.train(rows[np.sort(sample)])
            index.add(rows)
            build_s = time.monotonic() - began
            faiss.omp_set_num_threads(1)
            cells = grid(index, rows, queries, exact)
            faiss.omp_set_num_threads(2)
            result = {"space": name, "code": code, "nlist": ivf_of(index).nlist, "build_s": build_s, "cells": cells}
            report["results"].append(result)
            print_result(result)
            (args.out / "quantiser.json").write_text(json.dumps(report, indent=1))
        del rows
    print(f"\n| space | code | build s | {' | '.join(f'cheapest ≥ {t}' for t in TARGETS)} | best 10-R@10 |")
    print("|---|---|---|" + "---|" * len(TARGETS) + "---|")
    for result in report["results"]:
        best = max(cell["10_recall@10"] for cell in result["cells"])
        found = [cheapest(result["cells"], target) for target in TARGETS]
        text = [
            "–" if cell is None else f"nprobe {cell['nprobe']}, {cell['rescored']}×k: {cell['ms']:.2f} ms"
            for cell in found
        ]
        print(f"| {result['space']} | {result['code']} | {result['build_s']:.0f} | {' | '.join(text)} | {best:.3f} |")
    plot(report, args.out / "quantiser.png")


def print_result(result: dict) -> None:
    print(f"\n{result['space']} {result['code']} ({result['nlist']} lists, built in {result['build_s']:.0f} s)")
    print("nprobe " + "".join(f"{r:>16}" for r in RESCORED) + "   (re-scored × k: 10-R@10 / ms)")
    for nprobe in NPROBES:
        row = [cell for cell in result["cells"] if cell["nprobe"] == nprobe]
        if row:
            print(f"{nprobe:>6} " + "".join(f"{c['10_recall@10']:>8.3f} /{c['ms']:>6.2f}" for c in row), flush=True)


def plot(report: dict, path: Path) -> None:
    """10-recall@10 against ms per query, one line per space and code (each nprobe at its best re-scoring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, ax = plt.subplots(figsize=(7, 4.5))
    for result in report["results"]:
        frontier = []
        for cell in sorted(result["cells"], key=lambda cell: cell["ms"]):
            if not frontier or cell["10_recall@10"] > frontier[-1]["10_recall@10"]:
                frontier.append(cell)
        ax.plot(
            [c["ms"] for c in frontier],
            [c["10_recall@10"] for c in frontier],
            "o-",
            label=f"{result['space']} {result['code']}",
        )
    ax.set(xscale="log", xlabel="ms per query (search + re-scoring)", ylabel="10-recall@10 (copies)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{report['size']:,} crops, 768-d, one thread")
    figure.tight_layout()
    figure.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
