"""Cut a query into the views that vote for its place (vpr.voting; SearchOptions.ranking == "voting").

Every interface (Python API, CLI, gateway, bench) cuts here:
- a panorama (2:1 within vpr.panorama.is_equirectangular's tolerance) becomes the 7 gnomonic crops the
  gallery build cuts (vpr.panorama.crop_panorama with the default PanoramaConfig), so each view looks
  like the gallery items it is compared with;
- any other image (a photo) becomes PHOTO_VIEWS horizontal crops of PHOTO_VIEW_WIDTH of its width, full
  height, evenly spaced from the left edge to the right one.
"""

from __future__ import annotations

import numpy as np

from vpr.panorama import PanoramaConfig, crop_panorama, is_equirectangular

# Three views so that two agreeing views outvote a third (a majority exists) while the query costs only 3
# forward passes. Each keeps 60 % of the width, so every view still holds most of the scene (a narrower one
# loses the context a single view is recognised by) and neighbours share 40 % of the photo's width (two
# thirds of a view): an occluder or a changed facade at one side spoils one view, not all three.
# Chosen, not tuned: bench/bench_voting.py measures it against distance ranking.
PHOTO_VIEWS = 3
PHOTO_VIEW_WIDTH = 0.6


def photo_views(pixels: np.ndarray, count: int = PHOTO_VIEWS, width: float = PHOTO_VIEW_WIDTH) -> list[np.ndarray]:
    """`count` full-height crops of `width` × the image's width, from the left edge to the right one."""
    full = pixels.shape[1]
    view = max(1, round(full * width))
    if count == 1:
        return [np.ascontiguousarray(pixels)]
    starts = [round(i * (full - view) / (count - 1)) for i in range(count)]
    return [np.ascontiguousarray(pixels[:, start : start + view]) for start in starts]


def query_views(pixels: np.ndarray, config: PanoramaConfig = PanoramaConfig()) -> list[np.ndarray]:
    """A query image (H×W×3 uint8) -> its views: a panorama's gnomonic crops, else a photo's crops."""
    height, width = pixels.shape[:2]
    if is_equirectangular(width, height):
        return [crop.pixels for crop in crop_panorama(pixels, 0.0, config)]
    return photo_views(pixels)


def cut_queries(images: list[np.ndarray]) -> tuple[list[np.ndarray], list[int]]:
    """Each query's views, flattened in order, and how many each query has (what voting searches)."""
    views = [query_views(image) for image in images]
    return [view for group in views for view in group], [len(group) for group in views]
