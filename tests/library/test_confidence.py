"""Calibrated confidence and the no-match flag (vpr.calibration): the fit, the uncalibrated fallback, and a
flag decided by descriptor distance alone."""

import json
import math

import numpy as np
import pytest

from vpr.calibration import (
    PACKAGED_CALIBRATIONS,
    Calibration,
    calibration_for,
    calibrations_with,
    expected_calibration_error,
    fit,
    load_calibrations,
    packaged_calibrations,
)
from vpr.errors import InputError
from vpr.search import CONFIDENCE_TEMPERATURE, LocalSearcher, SearchOptions, confidences, no_match


def sample_from_model(temperature: float, no_match_distance: float, queries: int, k: int, seed: int):
    """Candidate distances (ascending per query) and labels drawn from the calibrated model itself."""
    rng = np.random.default_rng(seed)
    distances = np.sort(rng.uniform(0.1, 1.6, (queries, k)), axis=1)
    logits = np.concatenate([-distances, np.full((queries, 1), -no_match_distance)], axis=1) / temperature
    p = np.exp(logits - logits.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    labels = np.array([rng.choice(k + 1, p=row) for row in p])
    return distances, labels


@pytest.mark.parametrize("temperature, no_match_distance", [(0.08, 0.6), (0.2, 1.1)])
def test_the_fit_recovers_the_parameters_the_data_was_drawn_with(temperature, no_match_distance):
    distances, labels = sample_from_model(temperature, no_match_distance, queries=4000, k=10, seed=3)
    fitted = fit(distances, labels)
    assert fitted.temperature == pytest.approx(temperature, rel=0.1)
    assert fitted.no_match_distance == pytest.approx(no_match_distance, abs=0.05)


def test_the_fit_takes_missing_candidates_and_refuses_bad_labels():
    distances, labels = sample_from_model(0.1, 0.7, queries=2000, k=5, seed=4)
    padded = np.concatenate([distances, np.full((len(distances), 3), np.inf)], axis=1)
    padded_labels = np.where(labels == 5, 8, labels)  # "none" is the padded width
    fitted = fit(padded, padded_labels)
    assert fitted.temperature == pytest.approx(0.1, rel=0.15)
    with pytest.raises(InputError, match="labels must be 0 to 5"):
        fit(distances, np.full(len(distances), 6))
    with pytest.raises(InputError, match="missing"):
        fit(padded, np.full(len(padded), 6))


def test_calibrated_probabilities_include_the_no_match_mass():
    calibration = Calibration(temperature=0.1, no_match_distance=0.5)
    distances = [0.2, 0.4, 0.9]
    probabilities, none = calibration.probabilities(distances)
    weights = np.exp(-np.array([0.2, 0.4, 0.9, 0.5]) / 0.1)
    assert list(probabilities) + [none] == pytest.approx(list(weights / weights.sum()))
    assert confidences(distances, calibration=calibration) == [int(round(100 * p)) for p in probabilities]
    # far candidates: every confidence is low, where the uncalibrated softmax gives the nearest ~100
    far = [1.5, 1.8, 1.9]
    assert confidences(far)[0] >= 90 and max(confidences(far, calibration=calibration)) == 0


def test_an_uncalibrated_model_keeps_the_old_softmax_exactly():
    assert calibration_for("no-such-model-id") is None
    distances = [0.31, 0.35, 0.52, 0.9]
    weights = [math.exp(-d / CONFIDENCE_TEMPERATURE) for d in distances]
    old = [int(round(100 * w / sum(weights))) for w in weights]
    assert confidences(distances) == confidences(distances, calibration=None) == old
    assert no_match(distances, None) is None
    # re-ranked: the fused-score softmax, calibrated model or not
    scores = [30.0, 12.0, 11.0, 2.0]
    assert confidences(distances, scores, Calibration(0.1, 0.2)) == confidences(distances, scores)


def test_no_match_is_the_best_distance_beyond_d0_whatever_the_order():
    calibration = Calibration(temperature=0.05, no_match_distance=0.6)
    assert no_match([0.59, 0.9], calibration) is False
    assert no_match([0.9, 0.61], calibration) is True  # re-ranked hits come in score order
    assert no_match([], calibration) is True


def test_calibration_files_are_checked_and_extend_the_packaged_ones(tmp_path):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"some-model": {"temperature": 0.07, "no_match_distance": 0.4}}))
    table = calibrations_with(path)
    assert table["some-model"] == Calibration(0.07, 0.4)
    assert set(packaged_calibrations()) <= set(table)
    path.write_text(json.dumps({"some-model": {"temperature": 0.07}}))
    with pytest.raises(InputError, match="no_match_distance"):
        load_calibrations(path)
    with pytest.raises(InputError, match="temperature must be > 0"):
        Calibration(0.0, 0.4)
    with pytest.raises(InputError, match="does not exist"):
        load_calibrations(tmp_path / "missing.json")


def test_every_packaged_calibration_is_valid():
    # None ships yet: the synthetic city's fit flags almost every Gardens Point night query (README)
    table = load_calibrations(PACKAGED_CALIBRATIONS)
    for model_id, calibration in table.items():
        assert calibration.fitted_on and calibration.no_match_distance > 0, model_id


def test_expected_calibration_error():
    assert expected_calibration_error([0.95, 0.95], [1, 1]) == pytest.approx(0.05)
    assert expected_calibration_error([0.9, 0.1], [1, 0]) == pytest.approx(0.1)
    assert expected_calibration_error([0.5, 0.5, 0.5, 0.5], [1, 0, 1, 0]) == pytest.approx(0.0)


def test_a_tiny_matching_frame_is_not_flagged_and_a_far_best_distance_is(tmp_path, image_records, embedder):
    """Through the library's search: a calibration fitted on this gallery's own searches (near views of its
    images as matches, noise as non-matches), then a frame 40 px wide of a gallery image and flat greys."""
    from PIL import Image

    from vpr.gallery.store import GalleryStore
    from vpr.images import resize_long_side

    records = image_records(10)
    store = GalleryStore(tmp_path / "store")
    store.build("turin", records, embedder)
    searcher = LocalSearcher(store, embedder)
    options = SearchOptions(k=5)
    rng = np.random.default_rng(5)
    originals = [np.asarray(Image.open(r.path).convert("RGB")) for r in records]
    near = [np.clip(o.astype(int) + rng.integers(-25, 26, o.shape), 0, 255).astype(np.uint8) for o in originals]
    junk = [rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(6)]
    junk += [np.full((96, 128, 3), level, np.uint8) for level in (30, 200)]
    found = searcher.search_images(near + junk, options)
    distances = np.array([[p.distance for p in row] for row in found])
    # a near view's match is its own image (the others lie 100 m or more away); junk matches nothing
    labels = [next(i for i, p in enumerate(row) if p.pano_id == f"p{q}") for q, row in enumerate(found[: len(near)])]
    labels += [options.k] * len(junk)
    calibration = fit(distances, labels)
    calibrated = LocalSearcher(store, embedder, calibrations={embedder.model_id: calibration})

    tiny = resize_long_side(originals[4], 40)
    assert max(tiny.shape[:2]) == 40
    grey = np.full((480, 640, 3), 110, np.uint8)  # a grey level the fit did not see
    [tiny_result, grey_result] = calibrated.search_images([tiny, grey], options)
    assert tiny_result[0].pano_id == "p4"
    assert tiny_result[0].no_match is False and tiny_result[0].distance <= calibration.no_match_distance
    assert all(p.no_match is True for p in grey_result)
    assert grey_result[0].distance > calibration.no_match_distance
    assert grey_result[0].confidence < tiny_result[0].confidence
    # the uncalibrated searcher on the same store: today's softmax and no flag
    [old_grey] = searcher.search_images([grey], options)
    assert old_grey[0].no_match is None
    assert [p.confidence for p in old_grey] == confidences([p.distance for p in old_grey])
