import math

import numpy as np
import pytest

from vpr.errors import InputError
from vpr.panorama import PanoramaConfig, crop_panorama, cut_band


def equirect_pixel(azimuth_deg: float, elevation_deg: float, height: int) -> tuple[int, int]:
    """The (row, col) an equirectangular image of `height` uses for a direction (product convention)."""
    width = 2 * height
    col = int((azimuth_deg + 180.0) / 360.0 * width)
    row = int((90.0 - elevation_deg) / 180.0 * height)
    return row, col


def marker_panorama(directions, height=1792):
    pano = np.zeros((height, 2 * height, 3), np.uint8)
    for azimuth, elevation in directions:
        row, col = equirect_pixel(azimuth, elevation, height)
        pano[row - 2 : row + 3, col - 2 : col + 3] = 255
    return pano


def gnomonic_prediction(delta_deg, elevation_deg, fov_h_deg, fov_v_deg, size):
    """Analytic gnomonic projection of a direction onto a crop centred at azimuth 0, elevation 0."""
    height, width = size
    delta, elevation = math.radians(delta_deg), math.radians(elevation_deg)
    x = width / 2 + (width / 2) * math.tan(delta) / math.tan(math.radians(fov_h_deg) / 2)
    y = height / 2 - (height / 2) * math.tan(elevation) / math.cos(delta) / math.tan(math.radians(fov_v_deg) / 2)
    return y - 0.5, x - 0.5


def test_default_config_is_the_thesis_band():
    config = PanoramaConfig()
    assert config.crop_count == 7
    assert config.crop_size == (512, 512)
    assert config.band_fov_deg == pytest.approx(360 / 7)
    assert config.crop_fov_deg == pytest.approx(360 / 7)


@pytest.mark.parametrize("delta, elevation", [(10.0, 8.0), (-20.0, -15.0), (0.0, 20.0), (22.0, -3.0)])
def test_known_direction_lands_on_predicted_pixel(delta, elevation):
    config = PanoramaConfig()
    crop_index = 3  # centred on the panorama heading (relative azimuth 0)
    assert config.crop_azimuths()[crop_index] == pytest.approx(0.0)
    crops = crop_panorama(marker_panorama([(delta, elevation)]), 0.0, config)
    ys, xs = np.nonzero(crops[crop_index].pixels[..., 0] > 100)
    expected_y, expected_x = gnomonic_prediction(
        delta, elevation, config.crop_fov_deg, config.band_fov_deg, config.crop_size
    )
    assert xs.mean() == pytest.approx(expected_x, abs=1.5)
    assert ys.mean() == pytest.approx(expected_y, abs=1.5)


def test_crop_count_headings_and_no_overlap():
    config = PanoramaConfig()
    # A marker at each crop's centre must appear in exactly that crop, at its centre.
    pano = marker_panorama([(azimuth, 0.0) for azimuth in config.crop_azimuths()])
    crops = crop_panorama(pano, pano_heading_deg=100.0, config=config)
    assert [c.index for c in crops] == list(range(7))
    step = 360 / 7
    assert [c.heading_deg for c in crops] == pytest.approx([(100 - 180 + (i + 0.5) * step) % 360 for i in range(7)])
    for crop in crops:
        assert crop.pixels.shape == (512, 512, 3) and crop.pixels.dtype == np.uint8
        ys, xs = np.nonzero(crop.pixels[..., 0] > 100)
        assert xs.mean() == pytest.approx(255.5, abs=2) and ys.mean() == pytest.approx(255.5, abs=2)
        assert xs.max() - xs.min() < 12  # only its own marker: neighbours' markers lie outside


def test_band_position_height_count_and_overlap_are_configurable():
    config = PanoramaConfig(width=1024, band_height=128, band_center_deg=10.0, crop_count=4, overlap=0.2)
    pano = np.zeros((512, 1024, 3), np.uint8)
    band = cut_band(pano, config)
    assert band.shape == (128, 1024, 3)
    crops = crop_panorama(pano, 0.0, config)
    assert len(crops) == 4
    assert config.crop_fov_deg == pytest.approx(90 * 1.2)
    assert crops[0].pixels.shape[0] == 128 and crops[0].pixels.shape[1] > 128


def test_band_is_centred_on_the_horizon():
    pano = marker_panorama([(0.0, 0.0)])
    band = cut_band(pano, PanoramaConfig())
    ys, _ = np.nonzero(band[..., 0] > 100)
    assert ys.mean() == pytest.approx(255.5, abs=2)


def test_not_equirectangular_is_refused():
    with pytest.raises(InputError, match="not an equirectangular panorama"):
        crop_panorama(np.zeros((100, 300, 3), np.uint8), source="wide.jpg")
    with pytest.raises(InputError, match="overlap"):
        PanoramaConfig(overlap=1.5)
