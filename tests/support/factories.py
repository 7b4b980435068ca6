"""Small data factories shared by tests."""

import numpy as np

from vpr.training.synthetic_data import training_city


def textured_image(seed: int, height: int = 96, width: int = 128):
    """A distinct, natural-ish image per seed: coloured blobs and stripes, not white noise."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    image = np.zeros((height, width, 3), np.float32) + rng.uniform(0, 255, 3)
    for _ in range(6):
        cy, cx, r = rng.uniform(0, height), rng.uniform(0, width), rng.uniform(8, 40)
        mask = ((ys - cy) ** 2 + (xs - cx) ** 2) < r * r
        image[mask] = rng.uniform(0, 255, 3)
    period = rng.uniform(6, 30)
    image *= (0.75 + 0.25 * np.sin(xs / period + rng.uniform(0, 6)))[..., None]
    return np.clip(image, 0, 255).astype(np.uint8)


def tiny_training_sets(folder, panoramas: int = 12, queries: int = 24):
    """A training and a validation city (seeds 1000 and 1001, half the queries), small enough for a test."""
    small = dict(panoramas=panoramas, pano_height=256, query_size=(160, 120))
    return (
        training_city(folder, 1000, queries=queries, **small),
        training_city(folder, 1001, queries=queries // 2, **small),
    )
