"""The calibrated confidence and no-match flag through the gateway's HTTP v1 response and the SDK.

The session cluster serves a 64 px model the package has no calibration for, so the test fits one on the
cluster's own galleries (slightly changed gallery images as matches, noise and two greys as non-matches,
distances from the library's search over the same store and model) and hands it to a gateway through
`calibration_file`, the setting a deployment of such a model uses."""

import json

import numpy as np
import pytest
from PIL import Image

from tests.support.gateway import CLUSTER_LONG_SIDES, FakeClock, GatewayHarness, gateway_settings, jpeg_bytes
from vpr.calibration import Calibration, calibration_for, fit
from vpr.search import LocalSearcher, SearchOptions, confidences

K = 5


@pytest.fixture(scope="module")
def fitted(gateway_cluster) -> Calibration:
    from vpr.embedding import Embedder
    from vpr.gallery.store import GalleryStore
    from vpr.models import load_model

    embedder = Embedder(load_model(input_long_side=64), CLUSTER_LONG_SIDES)
    assert embedder.model_id == gateway_cluster.model_id
    assert calibration_for(embedder.model_id) is None  # else this test would not exercise the setting
    searcher = LocalSearcher(GalleryStore(gateway_cluster.store_root), embedder)
    rng = np.random.default_rng(11)
    matches, keys = [], []
    for city, items in gateway_cluster.items.items():
        for item, path in items:
            pixels = np.asarray(Image.open(path).convert("RGB")).astype(int)
            matches.append(np.clip(pixels + rng.integers(-20, 21, pixels.shape), 0, 255).astype(np.uint8))
            keys.append(item["key"])
    junk = [rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for _ in range(8)]
    junk += [np.full((120, 160, 3), level, np.uint8) for level in (30, 210)]
    found = searcher.search_images(matches + junk, SearchOptions(k=K))
    distances = np.array([[p.distance for p in row] for row in found])
    # a candidate is right when it is the query's own item; the junk shows no place
    correct = np.array([[p.item_key == key for p in row] for row, key in zip(found, keys + [None] * len(junk))])
    no_place = np.arange(len(found)) >= len(matches)
    return fit(distances, correct, no_place, "test: the session cluster's galleries")


@pytest.fixture(scope="module")
def calibrated_gw(gateway_cluster, fitted, tmp_path_factory):
    from fastapi.testclient import TestClient

    from services.gateway.app import create_app

    folder = tmp_path_factory.mktemp("calibrated-gateway")
    path = folder / "calibration.json"
    path.write_text(json.dumps({gateway_cluster.model_id: fitted.to_dict()}))
    url = f"sqlite:///{folder / 'gateway.db'}"
    settings = gateway_settings(gateway_cluster, url, folder / "storage", calibration_file=str(path))
    clock = FakeClock()
    app = create_app(settings, clock=clock)
    with TestClient(app) as client:
        yield GatewayHarness(app, client, clock, gateway_cluster, settings, url)
    app.state.gateway.database.dispose()


def test_a_flat_grey_image_is_flagged_and_its_confidence_is_low(calibrated_gw, fitted):
    user = calibrated_gw.user()
    grey = jpeg_bytes(np.full((240, 320, 3), 120, np.uint8))  # a level the fit did not see
    match, item = calibrated_gw.query_image("turin", 3)
    response = calibrated_gw.search(user, [grey, match], num_preds_per_query=K)
    assert response.status_code == 200, response.text
    grey_entry, match_entry = response.json()["results"]
    for entry in (grey_entry, match_entry):  # the calibrated formula over the returned distances
        distances = [p["knn_d"] for p in entry["predictions"]]
        assert [p["confidence"] for p in entry["predictions"]] == confidences(distances, calibration=fitted)
        assert entry["no_match"] is (min(distances) > fitted.no_match_distance)
    assert grey_entry["no_match"] is True and len(grey_entry["predictions"]) == K  # flagged, not refused
    assert grey_entry["predictions"][0]["confidence"] == 0  # beyond d₀, where no true match lies
    assert match_entry["no_match"] is False and match_entry["predictions"][0]["item_key"] == item["key"]
    assert match_entry["predictions"][0]["confidence"] > grey_entry["predictions"][0]["confidence"]


def test_the_sdk_reads_the_flag(calibrated_gw):
    from vpr.sdk import Client

    user = calibrated_gw.user()
    grey = jpeg_bytes(np.full((240, 320, 3), 120, np.uint8))
    match, _ = calibrated_gw.query_image("milan", 2)
    client = Client("http://testserver", user.key, http_client=calibrated_gw.client)
    grey_result, match_result = client.search([grey, match], k=K)
    assert grey_result.no_match is True and match_result.no_match is False
    assert grey_result.predictions and grey_result.predictions[0].confidence == 0


def test_an_uncalibrated_model_answers_null_and_the_old_softmax(gw):
    user = gw.user()
    response = gw.search(user, [jpeg_bytes(np.full((240, 320, 3), 120, np.uint8))], num_preds_per_query=K)
    [entry] = response.json()["results"]
    assert entry["no_match"] is None
    assert [p["confidence"] for p in entry["predictions"]] == confidences([p["knn_d"] for p in entry["predictions"]])
