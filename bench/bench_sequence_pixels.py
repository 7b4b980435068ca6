"""Raw-pixel differences for tiny frames: which patch size, and pixels alone or mixed with the descriptor.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_sequence_pixels.py [--data ../shared/data/gardens_point]

Conditions made in code from Gardens Point (bench/gp_tiny.py): every walk shrunk to 64×32 (squashed, as
the railway benchmark) and 64×36 (its own aspect) grey frames; the three pairs day_right → night_right,
day_left → night_right, day_left → day_right; the query walk one sequence at 1× (`--speeds 1x,2x,0.5x`
adds bench_sequence.py's retimed walks). For each condition the difference matrix is the descriptor's (the served
320+512 descriptor of the tiny frame, what a search without pixels uses), the pixels' (vpr.pixels
thumbnails at patch sizes 4, 8, 16, horizontal offsets 0 and ±4 px) or their mix at pixel weights 0.15,
0.25 and 0.5 (vpr.pixels.mix_differences), then searched by vpr.sequence with the product's defaults (full matrix, place contrast, speed memory).
R@1 within ±2 frames, online. Prints one table; the chosen row is what vpr.pixels' PATCH and
vpr.sequence's DEFAULT_PIXEL_WEIGHT hold. The data is read from shared/, never copied.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import torch
from gp_tiny import SIZES, tiny_descriptors, tiny_paths, tiny_walk
from gp_walks import DEFAULT_DATA, api_for
from PIL import Image

from vpr.pixels import mix_differences, pixel_differences, thumbnail
from vpr.sequence import SequenceOptions, dense_costs, search_frames

PAIRS = [("day_right", "night_right"), ("day_left", "night_right"), ("day_left", "day_right")]
LENGTHS = (1, 5, 10, 20)
TOLERANCE = 2
PATCHES = (4, 8, 16)
WEIGHTS = (0.15, 0.25, 0.5, 1.0)
SHIFTS = (0, 4)


def squared_l2(q: np.ndarray, g: np.ndarray) -> np.ndarray:
    return np.maximum((q * q).sum(1)[:, None] + (g * g).sum(1)[None, :] - 2 * q @ g.T, 0.0)


def retimed(rows: np.ndarray, speed: str) -> np.ndarray:
    return rows[::2] if speed == "2x" else np.repeat(rows, 2, axis=0) if speed == "0.5x" else rows


def recall(differences: np.ndarray, truth: np.ndarray, gallery_frames: np.ndarray, length: int) -> float:
    options = SequenceOptions(length=length)  # the product's defaults otherwise
    results = search_frames(dense_costs(differences, options), 1, options)
    top = np.array([gallery_frames[r.places[0]] for r in results])
    return float(np.mean(np.abs(top - truth) <= TOLERANCE))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, default=Path("var/bench/gp_tiny"))
    parser.add_argument("--store", type=Path, default=Path("var/bench/tiny_store"))
    parser.add_argument("--speeds", default="1x")
    parser.add_argument("--patches", default=",".join(map(str, PATCHES)))
    parser.add_argument("--weights", default=",".join(map(str, WEIGHTS)))
    parser.add_argument("--shifts", default=",".join(map(str, SHIFTS)))
    args = parser.parse_args()
    torch.set_num_threads(1)
    api = api_for(args.store)
    patches, shifts = [int(v) for v in args.patches.split(",")], [int(v) for v in args.shifts.split(",")]
    weights = [float(v) for v in args.weights.split(",")]
    print("| size | database → queries | speed | difference | " + " | ".join(f"L={n}" for n in LENGTHS) + " |")
    print("|---|---|---|---|" + "---|" * len(LENGTHS))
    means: dict[str, list[float]] = {}
    for size, (database, queries), speed in itertools.product(SIZES, PAIRS, args.speeds.split(",")):
        walks = {name: tiny_walk(args.data, args.out, size, name) for name in (database, queries)}
        gallery_frames = tiny_paths(walks[database])[1]
        truth = retimed(tiny_paths(walks[queries])[1], speed)
        cnn = squared_l2(retimed(tiny_descriptors(api, walks[queries]), speed), tiny_descriptors(api, walks[database]))
        variants = {"descriptor": cnn}
        for patch in patches:
            thumbs = {
                name: np.stack([thumbnail(Image.open(p), patch).ravel() for p in tiny_paths(walks[name])[0]])
                for name in walks
            }
            for shift in shifts:
                pix = pixel_differences(retimed(thumbs[queries], speed), thumbs[database], shift)
                for weight in weights:
                    name = "pixels" if weight == 1.0 else f"mix w={weight}"
                    variants[f"{name} p={patch} s={shift}"] = mix_differences(cnn, pix, weight)
        for label, differences in variants.items():
            figures = [recall(differences, truth, gallery_frames, n) for n in LENGTHS]
            means.setdefault(label, []).append(figures)
            print(
                f"| {size} | {database} → {queries} | {speed} | {label} | "
                + " | ".join(f"{f:.3f}" for f in figures)
                + " |",
                flush=True,
            )
    print("\nmean over every condition")
    print("| difference | " + " | ".join(f"L={n}" for n in LENGTHS) + " |")
    print("|---|" + "---|" * len(LENGTHS))
    for label, rows in means.items():
        print(f"| {label} | " + " | ".join(f"{f:.3f}" for f in np.mean(rows, axis=0)) + " |")


if __name__ == "__main__":
    main()
