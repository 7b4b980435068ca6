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


def sample_from_model(truth: Calibration, queries: int, k: int, seed: int):
    """Candidate distances (ascending per query), each candidate's correctness drawn from the calibrated
    model itself (d₀ lies beyond them all), and 5 % of the queries images of no place, lying beyond d₀."""
    rng = np.random.default_rng(seed)
    # each query's own shift and spread (night raises every distance; a distinctive place spreads them)
    shift, spread = rng.uniform(0.1, 0.5, (queries, 1)), rng.uniform(0.05, 0.4, (queries, 1))
    distances = shift + spread * np.sort(rng.uniform(0, 1, (queries, k)), axis=1)
    correct = rng.random((queries, k)) < np.array([truth.probabilities(row) for row in distances])
    no_place = rng.random(queries) < 0.05
    distances[no_place] += 1.0
    correct[no_place] = False
    return distances, correct, no_place


TRUTH = Calibration(intercept=-1.0, distance_weight=-2.0, gap_weight=12.0, no_match_distance=1.0)


def test_the_fit_recovers_the_model_the_data_was_drawn_with():
    distances, correct, no_place = sample_from_model(TRUTH, queries=6000, k=10, seed=3)
    fitted = fit(distances, correct, no_place, "test")
    assert fitted.intercept == pytest.approx(TRUTH.intercept, abs=0.25)
    assert fitted.distance_weight == pytest.approx(TRUTH.distance_weight, abs=0.5)
    assert fitted.gap_weight == pytest.approx(TRUTH.gap_weight, rel=0.1)
    # d₀ lies between the farthest true matches and the nearest image of no place
    assert np.percentile(distances[correct], 99) < fitted.no_match_distance < distances[no_place, 0].min()
    assert fitted.fitted_on == "test" and fitted.reference_rank == 10


def test_the_fit_takes_missing_candidates_and_refuses_bad_input():
    distances, correct, no_place = sample_from_model(TRUTH, queries=3000, k=10, seed=4)
    padded = distances.copy()
    padded[::2, 6:] = np.inf  # half the queries came back with 6 candidates
    kept = correct & np.isfinite(padded)
    fitted = fit(padded, kept, no_place)
    assert fitted.gap_weight > 0 and math.isfinite(fitted.intercept)
    with pytest.raises(InputError, match="missing"):
        fit(padded, correct, no_place)
    with pytest.raises(InputError, match="no place"):
        fit(distances, correct, np.zeros(len(distances), bool))
    with pytest.raises(InputError, match="queries × candidates"):
        fit(distances, correct[:, :5], no_place)


def test_calibrated_probabilities_read_the_distance_and_the_gap_to_the_reference_candidate():
    calibration = Calibration(intercept=-1.0, distance_weight=-2.0, gap_weight=10.0, no_match_distance=0.8)
    distances = [0.2, 0.4, 0.5] + [0.55] * 7 + [0.9, 0.95]  # d_ref: the 10th, 0.55 (any order)
    expected = [1 / (1 + math.exp(-(-1.0 - 2.0 * d + 10.0 * (0.55 - d)))) if d <= 0.8 else 0.0 for d in distances]
    assert list(calibration.probabilities(distances)) == pytest.approx(expected)
    assert list(calibration.probabilities(distances[::-1])) == pytest.approx(expected[::-1])
    assert confidences(distances, calibration=calibration) == [int(round(100 * p)) for p in expected]
    # fewer than 10 candidates: d_ref is the last one
    assert calibration.probabilities([0.2, 0.3])[0] == pytest.approx(1 / (1 + math.exp(-(-1.0 - 0.4 + 1.0))))
    # beyond d₀ no true match lies: 0, where the uncalibrated softmax gives the nearest ~100
    far = [1.5, 1.8, 1.9]
    assert confidences(far)[0] >= 90 and confidences(far, calibration=calibration) == [0, 0, 0]
    near_d0 = calibration.probabilities([0.7, 0.79, 0.81])  # d_ref = 0.81, beyond d₀ = 0.8
    assert list(near_d0[1:]) == [pytest.approx(1 / (1 + math.exp(-(-1.0 - 2.0 * 0.79 + 10.0 * 0.02)))), 0.0]


def test_an_uncalibrated_model_keeps_the_old_softmax_exactly():
    assert calibration_for("no-such-model-id") is None
    distances = [0.31, 0.35, 0.52, 0.9]
    weights = [math.exp(-d / CONFIDENCE_TEMPERATURE) for d in distances]
    old = [int(round(100 * w / sum(weights))) for w in weights]
    assert confidences(distances) == confidences(distances, calibration=None) == old
    assert no_match(distances, None) is None
    # re-ranked: the fused-score softmax, calibrated model or not
    scores = [30.0, 12.0, 11.0, 2.0]
    assert confidences(distances, scores, TRUTH) == confidences(distances, scores)


def test_no_match_is_the_best_distance_beyond_d0_whatever_the_order():
    calibration = Calibration(intercept=0.0, distance_weight=-1.0, gap_weight=5.0, no_match_distance=0.6)
    assert no_match([0.59, 0.9], calibration) is False
    assert no_match([0.9, 0.61], calibration) is True  # re-ranked hits come in score order
    assert no_match([], calibration) is True


def test_calibration_files_are_checked_and_extend_the_packaged_ones(tmp_path):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"some-model": TRUTH.to_dict()}))
    table = calibrations_with(path)
    assert table["some-model"] == TRUTH
    assert set(packaged_calibrations()) <= set(table)
    path.write_text(json.dumps({"some-model": {"intercept": 0.1, "distance_weight": -1.0, "gap_weight": 3.0}}))
    with pytest.raises(InputError, match="no_match_distance"):
        load_calibrations(path)
    with pytest.raises(InputError, match="gap_weight must be finite"):
        Calibration(0.0, -1.0, math.nan, 0.4)
    with pytest.raises(InputError, match="does not exist"):
        load_calibrations(tmp_path / "missing.json")


def test_the_served_default_descriptor_ships_a_valid_calibration():
    from vpr.models import DEFAULT_MODEL, load_model
    from vpr.multiscale import DEFAULT_LONG_SIDES, descriptor_model_id

    table = load_calibrations(PACKAGED_CALIBRATIONS)
    served = descriptor_model_id(load_model(DEFAULT_MODEL), DEFAULT_LONG_SIDES)  # the embedders' default
    assert served in table
    for model_id, calibration in table.items():
        assert "synthetic" in calibration.fitted_on and calibration.no_match_distance > 0, model_id
        assert calibration.gap_weight > 0, model_id  # a candidate that stands out is likelier right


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
    correct = np.array([[p.pano_id == f"p{q}" for p in row] for q, row in enumerate(found)])
    no_place = np.arange(len(found)) >= len(near)
    calibration = fit(distances, correct, no_place)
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
