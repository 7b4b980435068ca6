"""Crop voting in the library: how a query is cut into views (vpr.views), and the vote (vpr.voting) that
LocalSearcher and the router share."""

import numpy as np
import pytest

from tests.support.cluster import publish
from vpr.errors import InputError
from vpr.gallery.store import GalleryStore
from vpr.panorama import PanoramaConfig, crop_panorama
from vpr.search import LocalSearcher, SearchOptions
from vpr.views import PHOTO_VIEW_WIDTH, PHOTO_VIEWS, cut_queries, query_views
from vpr.voting import equal_runs, vote


def test_a_panorama_query_becomes_the_gallery_builds_seven_gnomonic_crops():
    rng = np.random.default_rng(0)
    panorama = rng.integers(0, 255, (300, 600, 3), np.uint8)  # 2:1
    views = query_views(panorama)
    gallery_crops = crop_panorama(panorama, 0.0, PanoramaConfig())
    assert len(views) == 7 == len(gallery_crops)
    assert all(np.array_equal(view, crop.pixels) for view, crop in zip(views, gallery_crops))
    assert views[0].shape == (512, 512, 3)


def test_a_photo_becomes_three_overlapping_crops_of_sixty_percent():
    photo = np.arange(96 * 100 * 3, dtype=np.uint32).reshape(96, 100, 3).astype(np.uint8)
    views = query_views(photo)
    assert (PHOTO_VIEWS, PHOTO_VIEW_WIDTH) == (3, 0.6) and len(views) == 3
    assert [v.shape for v in views] == [(96, 60, 3)] * 3
    assert np.array_equal(views[0], photo[:, 0:60])
    assert np.array_equal(views[1], photo[:, 20:80])  # neighbours share 40 of the 100 columns
    assert np.array_equal(views[2], photo[:, 40:100])
    # almost 2:1 but beyond the tolerance: still a photo
    assert len(query_views(np.zeros((100, 190, 3), np.uint8))) == 3
    flat, sizes = cut_queries([photo, np.zeros((100, 200, 3), np.uint8)])
    assert sizes == [3, 7] and len(flat) == 10


def _blue_red_photo():
    """100 px wide: 20 red columns at the left, blue elsewhere. Its views (0–60, 20–80, 40–100) are a third
    red, then all blue twice."""
    photo = np.zeros((40, 100, 3), np.uint8)
    photo[:, :20, 0] = 255
    photo[:, 20:, 2] = 255
    return photo


class MeanColourEmbedder:
    """Descriptor = the image's normalised mean colour: distances are what the test sets them to be."""

    model_id = "test-mean-colour"
    long_sides = ()

    def embed_pixels(self, images, progress=None):
        rows = np.array([image.reshape(-1, 3).mean(axis=0) for image in images], np.float32)
        return rows / np.linalg.norm(rows, axis=1, keepdims=True)


@pytest.fixture
def colour_searcher(tmp_path):
    store = GalleryStore(tmp_path / "store")
    embedder = MeanColourEmbedder()
    # place 0 looks like the whole photo (a fifth red), place 1 like its blue views, 2 and 3 like neither
    colours = np.array([[0.2, 0, 0.8], [0, 0, 1], [1, 0, 0], [0, 1, 0]], np.float32)
    colours /= np.linalg.norm(colours, axis=1, keepdims=True)
    publish(store, "turin", colours, [45.0, 45.1, 45.2, 45.3], [7.0, 7.1, 7.2, 7.3], model_id=embedder.model_id)
    return LocalSearcher(store, embedder)


@pytest.mark.parametrize("k", [1, 2])
def test_voting_picks_the_place_most_views_agree_on_where_distance_does_not(colour_searcher, k):
    photo = _blue_red_photo()
    [by_distance] = colour_searcher.search_images([photo], SearchOptions(k=k))
    [by_votes] = colour_searcher.search_images([photo], SearchOptions(k=k, ranking="voting"))
    assert by_distance[0].pano_id == "a0"  # the whole photo is nearest place 0
    # k=1: two views vote for place 1, one for place 0; k=2: three each, and place 1's best hit is nearer
    assert by_votes[0].pano_id == "a1" and by_votes[0].distance == pytest.approx(0.0, abs=1e-5)
    assert len(by_votes) == k and len({p.pano_id for p in by_votes}) == k  # one prediction per place
    assert [p.rank for p in by_votes] == list(range(1, k + 1))


def test_vote_counts_each_view_once_per_place_and_reports_the_best_hit():
    hits = [[(0.10, "x"), (0.30, "y")], [(0.20, "y"), (0.25, "z"), (0.26, "y")], [(0.05, "w"), (0.40, "y")]]
    ranked = vote(hits, 3, place=lambda hit: hit[1], distance=lambda hit: hit[0])
    assert ranked == [(0.20, "y"), (0.05, "w"), (0.10, "x")]  # y: 3 votes; then w beats x on distance


def test_equal_runs_cut_a_mixed_batch_for_the_routers_equal_groups():
    assert equal_runs([3, 3, 7, 3], 16) == [(0, 2), (2, 1), (3, 1)]
    assert equal_runs([7, 7, 7], 16) == [(0, 2), (2, 1)]
    assert equal_runs([20], 16) == [(0, 1)]


def test_bad_rankings_and_view_counts_are_refused_naming_the_field(colour_searcher):
    with pytest.raises(InputError) as refused:
        SearchOptions(ranking="foo")
    assert refused.value.field == "ranking" and "voting" in refused.value.message
    descriptors = MeanColourEmbedder().embed_pixels([_blue_red_photo()] * 3)
    with pytest.raises(InputError, match="view") as refused:
        colour_searcher.search_descriptors(descriptors, SearchOptions(ranking="voting"), views=[2])
    with pytest.raises(InputError) as refused:
        colour_searcher.search_descriptors(descriptors, SearchOptions(ranking="voting"))
    assert refused.value.field == "views"
