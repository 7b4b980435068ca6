"""Gardens Point walks shrunk to tiny greyscale frames (64×32 and 64×36), for the raw-pixel sequence bench.

    OMP_NUM_THREADS=1 .venv/bin/python bench/gp_tiny.py [--data ../shared/data/gardens_point]

Each frame of each walk is resized (Lanczos) to 64×32 (squashed, as the railway benchmark's frames are)
and 64×36 (Gardens Point's own 16:9 aspect), converted to grey and written as PNG under
var/bench/gp_tiny/<size>/<walk>/, with a CSV per walk (path, lat, lng, frame) that the product builds
a gallery from. The served descriptor of every tiny frame is cached beside them (.npy keyed by the model
id), so the benches embed nothing twice. The data is read from shared/, never copied into the repo.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
from pathlib import Path

import numpy as np
import torch
from gp_walks import DEFAULT_DATA, api_for
from PIL import Image

SIZES = {"64x32": (64, 32), "64x36": (64, 36)}
WALKS = ("day_right", "day_left", "night_right")


def tiny_walk(data: Path, out: Path, size: str, name: str) -> Path:
    """Write the walk's tiny frames once; return its CSV."""
    folder = out / size / name
    csv_path = out / size / f"{name}.csv"
    if csv_path.exists():
        return csv_path
    folder.mkdir(parents=True, exist_ok=True)
    with open(data / f"{name}.csv", newline="") as handle:
        rows = sorted(csv.DictReader(handle), key=lambda row: int(row["frame"]))
    for row in rows:
        image = Image.open(data / row["path"]).convert("L").resize(SIZES[size], Image.LANCZOS)
        image.save(folder / (Path(row["path"]).stem + ".png"))
        row["path"] = str((folder / (Path(row["path"]).stem + ".png")).resolve())
    with open(csv_path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["path", "lat", "lng", "frame"])
        writer.writeheader()
        writer.writerows(rows)
    return csv_path


def tiny_paths(csv_path: Path) -> tuple[list[str], np.ndarray]:
    with open(csv_path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    return [row["path"] for row in rows], np.array([int(row["frame"]) for row in rows])


def tiny_descriptors(api, csv_path: Path) -> np.ndarray:
    """The walk's served descriptors in frame order, embedded once per model id."""
    tag = hashlib.sha256(api.embedder.model_id.encode()).hexdigest()[:12]
    cache = csv_path.with_name(f"{csv_path.stem}-{tag}.npy")
    if cache.exists():
        return np.load(cache)
    descriptors = api.embedder.embed_files(tiny_paths(csv_path)[0])
    np.save(cache, descriptors)
    return descriptors


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, default=Path("var/bench/gp_tiny"))
    parser.add_argument("--store", type=Path, default=Path("var/bench/tiny_store"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    api = api_for(args.store)
    for size in SIZES:
        for name in WALKS:
            csv_path = tiny_walk(args.data, args.out, size, name)
            print(size, name, tiny_descriptors(api, csv_path).shape, flush=True)


if __name__ == "__main__":
    main()
