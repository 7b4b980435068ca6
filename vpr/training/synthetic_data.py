"""Training data from the synthetic renderer (vpr.synthetic): cities of their own, never a demo city, a
benchmark's or a test's. Each city's panoramas are cut into the gallery's crops as a build would cut them,
and its queries stand within `max_offset_m` of a panorama, so each has a potential positive within 10 m
(panoramas lie 13.5 m apart along the streets)."""

from __future__ import annotations

from pathlib import Path

from vpr.cropping import crop_records
from vpr.datasets import read_images, read_panorama_metadata
from vpr.errors import InputError
from vpr.synthetic import QueryDefaults, write_city
from vpr.training.data import TrainingSet

# Seeds already taken: the demo cities 0-2, the validation suite 23, the synthetic drives 31. Training
# cities draw from here up, and a held-out city's seed is never a training city's.
FIRST_TRAINING_SEED = 1000
CENTRE = (43.7696, 11.2558)  # Florence: no demo city
CITY_SPACING_DEG = 0.1  # each seed's city 11 km north of the previous: no two cities' places overlap


def training_cities(out_dir: str | Path, seeds, **options) -> TrainingSet:
    """Several training cities as one set (their places lie apart, so no pair crosses cities)."""
    return TrainingSet.joined([training_city(out_dir, seed, **options) for seed in seeds])


def training_city(
    out_dir: str | Path,
    seed: int,
    panoramas: int = 40,
    queries: int = 120,
    night_fraction: float = 0.5,
    max_offset_m: float = 8.0,
    pano_height: int = 512,
    query_size: tuple[int, int] = (320, 240),
) -> TrainingSet:
    """Render (once: a finished folder is reused) a synthetic city named by its seed and return it as a
    TrainingSet of crops and day/night queries."""
    if seed < FIRST_TRAINING_SEED:
        raise InputError(f"training seeds start at {FIRST_TRAINING_SEED}; {seed} is another dataset's", field="seed")
    name = f"train-{seed}"
    folder = Path(out_dir) / f"{name}-{panoramas}p-{queries}q-{pano_height}"
    if not (folder / "crops.csv").exists():
        width, height = query_size
        defaults = QueryDefaults(max_offset_m=max_offset_m, night_fraction=night_fraction, width=width, height=height)
        write_city(
            name,
            folder,
            panoramas,
            queries,
            seed=seed,
            query_defaults=defaults,
            pano_height=pano_height,
            center=(CENTRE[0] + CITY_SPACING_DEG * (seed - FIRST_TRAINING_SEED), CENTRE[1]),
        )
        crop_records(read_panorama_metadata(folder / "panoramas.csv", name), folder)  # writes crops.csv last
    return TrainingSet(f"synthetic {name}", read_images(folder / "crops.csv"), read_images(folder / "queries.csv"))
