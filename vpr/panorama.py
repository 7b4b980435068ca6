"""Equirectangular panorama → horizontal band → undistorted (gnomonic) crops.

Conventions (shared with the synthetic generator): column x of a W-wide equirectangular
image looks at azimuth `heading + (x + 0.5) / W * 360 - 180` (the centre column faces the
panorama's heading, compass degrees clockwise from north); row y of an H-high one looks at
elevation `90 - (y + 0.5) / H * 180`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import py360convert
from PIL import Image

from vpr.errors import InputError


@dataclass(frozen=True)
class PanoramaConfig:
    """How a panorama is cut. The defaults give the thesis's 512×3584 band and 7 crops of 512²."""

    width: int = 3584  # the equirectangular image is resized to width × width/2 first
    band_height: int = 512
    band_center_deg: float = 0.0  # elevation of the band's centre row; + is up
    crop_count: int = 7
    overlap: float = 0.0  # fraction of each crop's width shared with each neighbour

    def __post_init__(self):
        if self.crop_count < 1:
            raise InputError("must be at least 1", field="crop_count")
        if not 0.0 <= self.overlap < 1.0:
            raise InputError("must be in [0, 1)", field="overlap")
        if not 0 < self.band_height <= self.width // 2:
            raise InputError(f"must be in (0, {self.width // 2}]", field="band_height")
        if not math.isfinite(self.band_center_deg) or abs(self.band_center_deg) + self.band_fov_deg / 2 > 90:
            raise InputError("band leaves the sphere", field="band_center_deg")

    @property
    def band_fov_deg(self) -> float:
        return self.band_height / (self.width / 2) * 180.0

    @property
    def crop_fov_deg(self) -> float:
        return 360.0 / self.crop_count * (1.0 + self.overlap)

    @property
    def crop_size(self) -> tuple[int, int]:
        """(height, width) of a crop: as tall as the band, as wide as its field of view needs."""
        half_v = math.radians(self.band_fov_deg / 2)
        half_h = math.radians(self.crop_fov_deg / 2)
        return self.band_height, max(1, round(self.band_height * math.tan(half_h) / math.tan(half_v)))

    def crop_azimuths(self) -> list[float]:
        """Centre azimuth of each crop relative to the panorama heading, in degrees."""
        step = 360.0 / self.crop_count
        return [-180.0 + (index + 0.5) * step for index in range(self.crop_count)]


@dataclass(frozen=True)
class Crop:
    index: int
    heading_deg: float  # compass heading of the crop's optical axis
    pixels: np.ndarray


def is_equirectangular(width: int, height: int) -> bool:
    """Whether a width × height image is 2:1 (within 1 %, or 2 px for small ones): an equirectangular panorama.
    The gallery build refuses other shapes; a voted query (vpr.views) is cut as a panorama when this holds."""
    return abs(width - 2 * height) <= max(2, 0.01 * width)


def to_equirectangular(pixels: np.ndarray, config: PanoramaConfig, source: str = "<panorama>") -> np.ndarray:
    """Check the 2:1 shape and resize to the configured width."""
    height, width = pixels.shape[:2]
    if not is_equirectangular(width, height):
        raise InputError(
            f"{width}×{height} is not an equirectangular panorama (width must be 2 × height)", source=source
        )
    size = (config.width, config.width // 2)
    if (width, height) == size:
        return pixels
    return np.asarray(Image.fromarray(pixels).resize(size, Image.Resampling.BILINEAR))


def cut_band(equirect: np.ndarray, config: PanoramaConfig) -> np.ndarray:
    """The horizontal band (default 512×3584) around `band_center_deg`; what the gallery keeps."""
    height = equirect.shape[0]
    center_row = (90.0 - config.band_center_deg) / 180.0 * height
    top = int(round(center_row - config.band_height / 2))
    return equirect[top : top + config.band_height]


def crop_panorama(
    pixels: np.ndarray,
    pano_heading_deg: float = 0.0,
    config: PanoramaConfig = PanoramaConfig(),
    source: str = "<panorama>",
) -> list[Crop]:
    """Cut a panorama into `crop_count` gnomonic crops spanning the band, labelled by index and heading."""
    equirect = to_equirectangular(pixels, config, source)
    height, width = config.crop_size
    fov = (config.crop_fov_deg, config.band_fov_deg)
    crops = []
    for index, azimuth in enumerate(config.crop_azimuths()):
        view = py360convert.e2p(equirect, fov, azimuth, config.band_center_deg, (height, width), mode="bilinear")
        crops.append(
            Crop(
                index=index,
                heading_deg=(pano_heading_deg + azimuth) % 360.0,
                pixels=np.ascontiguousarray(view.astype(np.uint8)),
            )
        )
    return crops
