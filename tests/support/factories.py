"""Small data factories shared by tests."""

import numpy as np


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
