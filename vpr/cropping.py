"""Panorama records → band image + gnomonic crop files + a crops manifest that the gallery build reads."""

from __future__ import annotations

import csv
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
from PIL import Image

from vpr.datasets import ImageRecord
from vpr.images import decode_image
from vpr.panorama import PanoramaConfig, crop_panorama, cut_band, to_equirectangular

# `seq`: the panorama's sequence position (vpr.sequence), empty when it has none, so that a gallery built
# from crops.csv keeps the panoramas' order.
CROP_COLUMNS = ("path", "lat", "lng", "city", "date", "heading", "pano_id", "crop_index", "pano_path", "seq")


def _save_jpeg(pixels: np.ndarray, path: Path, quality: int = 90) -> None:
    # Write then rename, so a kill never leaves a half-written crop that a rerun would trust.
    temporary = path.with_name(f".{path.name}.tmp")
    Image.fromarray(pixels).save(temporary, format="JPEG", quality=quality)
    os.replace(temporary, path)


def crop_records(
    panoramas: list[ImageRecord], out_dir: str | Path, config: PanoramaConfig = PanoramaConfig(), progress=None
) -> list[ImageRecord]:
    """Cut each panorama into crops under `out_dir/crops/`; writes `out_dir/crops.csv`.

    Panoramas whose crops all exist already are not decoded again, so a rerun after a kill
    only does what is left.
    """
    out_dir = Path(out_dir)
    (out_dir / "crops").mkdir(parents=True, exist_ok=True)
    (out_dir / "bands").mkdir(parents=True, exist_ok=True)
    records: list[ImageRecord] = []
    headings = config.crop_azimuths()
    for panorama in panoramas:
        band_path = out_dir / "bands" / f"{panorama.pano_id}.jpg"
        crop_paths = [out_dir / "crops" / f"{panorama.pano_id}_{i}.jpg" for i in range(config.crop_count)]
        if not (band_path.exists() and all(p.exists() for p in crop_paths)):
            pixels = decode_image(panorama.path).pixels
            equirect = to_equirectangular(pixels, config, panorama.path)
            _save_jpeg(np.ascontiguousarray(cut_band(equirect, config)), band_path)
            for crop, path in zip(crop_panorama(equirect, panorama.heading or 0.0, config, panorama.path), crop_paths):
                _save_jpeg(crop.pixels, path)
        for index, path in enumerate(crop_paths):
            records.append(
                replace(
                    panorama,
                    path=str(path.resolve()),
                    crop_index=index,
                    heading=((panorama.heading or 0.0) + headings[index]) % 360.0,
                    pano_path=str(band_path.resolve()),
                )
            )
        if progress:
            progress(1)
    write_crop_manifest(records, out_dir / "crops.csv")
    return records


def write_crop_manifest(records: list[ImageRecord], path: Path) -> None:
    base = path.parent.resolve()
    temporary = path.with_name(f".{path.name}.tmp")
    with temporary.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(CROP_COLUMNS)
        for r in records:
            writer.writerow(
                [
                    os.path.relpath(r.path, base),
                    f"{r.lat:.7f}",
                    f"{r.lng:.7f}",
                    r.city,
                    r.date,
                    f"{r.heading:.2f}",
                    r.pano_id,
                    r.crop_index,
                    os.path.relpath(r.pano_path, base),
                    "" if r.seq is None else r.seq,
                ]
            )
    os.replace(temporary, path)
