"""Gardens Point walks for the sequence bench: galleries built through the VPR API, query descriptors cached.

    OMP_NUM_THREADS=1 .venv/bin/python bench/gp_walks.py [--store var/bench/sequence_store]

Builds day_right and day_left as galleries (the served multi-scale descriptor, ONNX Runtime as the
embedders run it) and embeds every walk once as queries, cached as .npy under the store keyed by the
model id, so the sequence bench's re-runs embed nothing. The data is read from shared/, never copied.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
from pathlib import Path

import numpy as np
import torch

from vpr.api import VPR
from vpr.descriptor import DescriptorSpec

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gardens_point"
GALLERIES = ("day_right", "day_left")
WALKS = ("day_right", "day_left", "night_right")


def walk(data: Path, name: str) -> tuple[list[str], np.ndarray]:
    """A walk's image paths and frame numbers, in frame order (the CSV's `frame` column)."""
    csv_path = data / f"{name}.csv"
    with open(csv_path, newline="") as handle:
        rows = sorted(csv.DictReader(handle), key=lambda row: int(row["frame"]))
    return [str((data / row["path"]).resolve()) for row in rows], np.array([int(row["frame"]) for row in rows])


def city_of(name: str) -> str:
    return "gp-" + name.replace("_", "-")


def api_for(store: Path, threads: int = 1) -> VPR:
    spec = DescriptorSpec(engine="onnxruntime")
    embedder = spec.embedder(threads=threads, cache_dir=store / ".onnx-cache")
    return VPR(store, progress=False, embedder=embedder)


def query_descriptors(api: VPR, data: Path, name: str) -> np.ndarray:
    """The walk's descriptors in frame order, embedded once per model id and cached beside the store."""
    paths, _ = walk(data, name)
    tag = hashlib.sha256(api.embedder.model_id.encode()).hexdigest()[:12]
    cache = api.store.root / "queries" / f"{name}-{tag}.npy"
    if cache.exists():
        return np.load(cache)
    descriptors = api.embedder.embed_files(paths)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.save(cache, descriptors)
    return descriptors


def prepare(store: Path, data: Path, threads: int = 1) -> VPR:
    api = api_for(store, threads)
    for name in GALLERIES:
        api.build(city_of(name), data / f"{name}.csv")
    for name in WALKS:
        query_descriptors(api, data, name)
    return api


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--store", type=Path, default=Path("var/bench/sequence_store"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    prepare(args.store, args.data)
    print("prepared", args.store)


if __name__ == "__main__":
    main()
