"""Fixtures for the library tests: the shared benchmark data, a counting embedder, small geo-tagged image sets."""

from pathlib import Path

import pytest

from tests.support.factories import textured_image

SHARED = Path(__file__).resolve().parents[3] / "shared"  # beside the repository root (this is tests/library/)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    data = SHARED / "data"
    if not (data / "gardens_point").is_dir():
        pytest.skip(f"benchmark data not found at {data}")
    return data


@pytest.fixture
def embedder(model):
    """A fresh counter over the session's model: tests read `images_embedded`."""
    from vpr.embedding import Embedder

    return Embedder(model)


@pytest.fixture
def image_records(tmp_path):
    """Make `count` geo-tagged JPEGs spread over ~1 km around Turin; returns ImageRecords."""
    from PIL import Image

    from vpr.datasets import ImageRecord
    from vpr.geo import offset_to_lat_lng

    def make(count: int, start: int = 0, folder: str = "images"):
        out = tmp_path / folder
        out.mkdir(exist_ok=True)
        records = []
        for seed in range(start, start + count):
            path = out / f"img{seed:04d}.jpg"
            Image.fromarray(textured_image(seed)).save(path, quality=92)
            lat, lng = offset_to_lat_lng(45.07, 7.68, (seed % 10) * 100.0, (seed // 10) * 100.0)
            records.append(
                ImageRecord(
                    path=str(path),
                    lat=float(lat),
                    lng=float(lng),
                    city="turin",
                    date="2020-01",
                    pano_id=f"p{seed}",
                    crop_index=0,
                )
            )
        return records

    return make
