"""Photometric and geometric augmentations of training images: colour jitter (brightness and contrast),
saturation, a random perspective and a rotation, each drawn afresh per copy.

The trainer caches the frozen stages' output (vpr.training.trainer.CachedTrunk), so an augmentation cannot
be redrawn at every step: each image is augmented into a fixed number of copies, cached beside it, and
every use of the image draws one of them or the original. Pillow does the resampling and colour
enhancement; only the perspective's coefficients are solved here, since Pillow takes them, not corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageEnhance

from vpr.errors import InputError


@dataclass(frozen=True)
class Augmentation:
    brightness: float = 0.3  # factor drawn from [1 - b, 1 + b]
    contrast: float = 0.3
    saturation: float = 0.3
    perspective: float = 0.1  # each corner moves up to this share of the side, inwards or outwards
    rotation_deg: float = 5.0  # angle drawn from [-r, r]

    def __post_init__(self):
        for name in ("brightness", "contrast", "saturation", "perspective"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise InputError(f"augmentation {name} must be in [0, 1), got {getattr(self, name)}", field=name)
        if not 0.0 <= self.rotation_deg <= 45.0:
            raise InputError(f"augmentation rotation_deg must be in [0, 45], got {self.rotation_deg}", field="rotation")


def perspective_coefficients(corners_out: np.ndarray, corners_in: np.ndarray) -> np.ndarray:
    """Pillow's 8 PERSPECTIVE coefficients, which map each output pixel to the input pixel it samples:
    x_in = (a x + b y + c) / (g x + h y + 1), y_in = (d x + e y + f) / (g x + h y + 1), from 4 pairs."""
    rows, values = [], []
    for (x, y), (u, v) in zip(corners_out, corners_in):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        values += [u, v]
    return np.linalg.solve(np.array(rows, dtype=np.float64), np.array(values, dtype=np.float64))


def augment(pixels: np.ndarray, augmentation: Augmentation, rng: np.random.Generator) -> np.ndarray:
    """One augmented copy of an H×W×3 uint8 image, the same shape and dtype."""
    if pixels.ndim != 3 or pixels.shape[2] != 3 or pixels.dtype != np.uint8:
        raise InputError(f"augmentation needs an H×W×3 uint8 image, got {pixels.dtype} {pixels.shape}", field="image")
    height, width = pixels.shape[:2]
    image = Image.fromarray(pixels)

    def factor(spread: float) -> float:
        return float(rng.uniform(1.0 - spread, 1.0 + spread))

    image = ImageEnhance.Brightness(image).enhance(factor(augmentation.brightness))
    image = ImageEnhance.Contrast(image).enhance(factor(augmentation.contrast))
    image = ImageEnhance.Color(image).enhance(factor(augmentation.saturation))
    if augmentation.perspective:
        corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], dtype=np.float64)
        moved = corners + rng.uniform(-1, 1, size=(4, 2)) * augmentation.perspective * np.array([width, height])
        coefficients = perspective_coefficients(corners, moved)
        image = image.transform((width, height), Image.Transform.PERSPECTIVE, tuple(coefficients), Image.BILINEAR)
    if augmentation.rotation_deg:
        angle = float(rng.uniform(-augmentation.rotation_deg, augmentation.rotation_deg))
        image = image.rotate(angle, resample=Image.BILINEAR)
    return np.asarray(image)
