"""Synthetic drives for the sequence bench: the route's panorama gallery built through the VPR API, the
drives' descriptors cached.

    OMP_NUM_THREADS=1 .venv/bin/python bench/drive_walks.py [--store var/bench/sequence_store]

Renders (once) city SEED's route and its drives at 0.5×, 1× and 2× the gallery's spacing
(vpr.synthetic_drives; seed 31, which no demo (0-2), calibration (7) or validation suite (23) uses) under
var/bench/drives/, builds the panoramas as a gallery (cropped as PANORAMAS: 896-row panoramas, a
256-row band, 7 crops of 256², the product's cut at half scale, so the bench renders and embeds in
minutes) and embeds each drive once as queries, cached as .npy keyed by the model id.
"""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path

import numpy as np

from vpr.panorama import PanoramaConfig
from vpr.synthetic_drives import SPEEDS, write_drives

SEED = 31
CITY_NAME = "turin"  # the demo centre; the seed makes it another city
GALLERY = "drives-s31"
PANO_HEIGHT = 896
PANORAMAS = PanoramaConfig(width=2 * PANO_HEIGHT, band_height=256, crop_count=7)
FRAME_SIZE = (320, 240)


def rendered(root: Path) -> dict:
    """The route and its drives, rendered once (a marker file says the rendering finished)."""
    done = root / "rendered.txt"
    if not done.exists():
        write_drives(CITY_NAME, root, seed=SEED, pano_height=PANO_HEIGHT, frame_size=FRAME_SIZE)
        done.write_text("ok\n")
    return {
        "panoramas_csv": root / "panoramas.csv",
        "drives": {f"{s:g}x": root / "drives" / f"{s:g}x.csv" for s in SPEEDS},
    }


def drive(csv_path: Path) -> tuple[list[str], np.ndarray]:
    """A drive's frame paths in frame order and each frame's true place (the nearest panorama's seq)."""
    with open(csv_path, newline="") as handle:
        rows = sorted(csv.DictReader(handle), key=lambda row: int(row["frame"]))
    return [str(csv_path.parent.parent / row["path"]) for row in rows], np.array([int(row["place"]) for row in rows])


def drive_descriptors(api, csv_path: Path) -> np.ndarray:
    tag = hashlib.sha256(api.embedder.model_id.encode()).hexdigest()[:12]
    cache = api.store.root / "queries" / f"drive-{csv_path.stem}-{tag}.npy"
    if cache.exists():
        return np.load(cache)
    descriptors = api.embedder.embed_files(drive(csv_path)[0])
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.save(cache, descriptors)
    return descriptors


def prepare_drives(api, root: Path) -> dict:
    files = rendered(root)
    api.build(GALLERY, panoramas=files["panoramas_csv"], config=PANORAMAS)
    for csv_path in files["drives"].values():
        drive_descriptors(api, csv_path)
    return files
