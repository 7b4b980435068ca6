"""ranking=voting over HTTP against the real gRPC test cluster: each upload cut into views (vpr.views) and voted
by the router (vpr.voting); on the thesis endpoint, tot_q=N files as the views of one place."""

from __future__ import annotations

import pytest

from tests.gateway.test_gateway_api import THESIS
from vpr.search import confidences


def test_voting_answers_one_result_per_image_one_prediction_per_place(gw):
    user = gw.user()
    data, item = gw.query_image("turin", 3)
    other, other_item = gw.query_image("milan", 5)
    response = gw.search(user, [data, other], num_preds_per_query=5, ranking="voting")
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["parameters"]["ranking"] == "voting" and "views_ms" in body["latency_ms"]
    first, second = body["results"]
    assert [first["query"]["name"], second["query"]["name"]] == ["q0.jpg", "q1.jpg"]
    # most of a gallery image's three crops find the image itself
    assert first["predictions"][0]["pano_id"] == item["pano_id"]
    assert second["predictions"][0]["pano_id"] == other_item["pano_id"]
    for entry in (first, second):
        predictions = entry["predictions"]
        assert len(predictions) == 5 and len({(p["city"], p["pano_id"]) for p in predictions}) == 5
        assert [p["rank"] for p in predictions] == [1, 2, 3, 4, 5]
        # confidence: the documented formula over each place's best distance, in the vote order
        assert [p["confidence"] for p in predictions] == confidences([p["knn_d"] for p in predictions])
    # a crop is not the whole image: the voted best hit lies farther than the image's own exact match
    assert first["predictions"][0]["knn_d"] > 1e-4
    plain = gw.search(user, [data], num_preds_per_query=5).json()["results"][0]
    assert plain["predictions"][0]["knn_d"] == pytest.approx(0.0, abs=1e-4)


@pytest.mark.parametrize(
    "params, field",
    [
        ({"ranking": "foo"}, "ranking"),
        ({"ranking": "Voting"}, "ranking"),
        ({"ranking": "voting", "sequence": "true"}, "ranking"),
    ],
)
def test_bad_rankings_are_refused_naming_the_parameter(gw, params, field):
    user = gw.user()
    data, _ = gw.query_image()
    response = gw.search(user, [data], **params)
    assert response.status_code == 400, response.text
    error = response.json()["error"]
    assert error["field"] == field and "distance" in error["message"]


def test_thesis_tot_q_makes_files_the_views_of_one_place(gw):
    user = gw.user()
    a, item = gw.query_image("turin", 2)
    b, _ = gw.query_image("milan", 6)
    files = [("file[]", (f"v{i}.jpg", data, "image/jpeg")) for i, data in enumerate([a, b, a])]
    url = f"{THESIS}?uid={user.id}&apiKey={user.key}&num_predictions=1"
    voted = gw.client.post(f"{url}&ranking=voting&tot_q=3", files=files)
    assert voted.status_code == 200, voted.text
    [entry] = voted.json()  # three files, one place
    assert entry["predictions"][0]["pano_id"] == item["pano_id"]  # two of the three views are of it
    assert entry["predictions"][0]["knn_d"] == "0.000"  # reported by its best hit: an exact file
    # without voting tot_q stays informational, as the thesis's clients send it
    plain = gw.client.post(f"{url}&tot_q=3", files=files)
    assert plain.status_code == 200 and len(plain.json()) == 3
    # tot_q=1 (or none) with voting: each file is cut into its own views
    cut = gw.client.post(f"{url}&ranking=voting&tot_q=1", files=files)
    assert cut.status_code == 200 and len(cut.json()) == 3
    uneven = gw.client.post(f"{url}&ranking=voting&tot_q=2", files=files)
    assert uneven.status_code == 400 and uneven.json()["error"]["field"] == "tot_q"


def test_the_sdk_sends_the_ranking_and_reads_the_views(gw):
    from vpr.sdk import Client, GatewayError

    user = gw.user()
    data, _ = gw.query_image("milan", 6)
    raw = gw.search(user, [data], num_preds_per_query=4, ranking="voting").json()["results"][0]
    client = Client("http://testserver", user.key, http_client=gw.client)
    [result] = client.search([data], k=4, ranking="voting")
    assert result.views == raw["views"] == 3
    assert [(p.item_key, p.knn_d) for p in result.predictions] == [
        (p["item_key"], p["knn_d"]) for p in raw["predictions"]
    ]
    [plain] = client.search([data], k=4)
    assert plain.views is None and plain.predictions[0].knn_d < result.predictions[0].knn_d
    with pytest.raises(GatewayError) as refused:
        client.search([data], ranking="most-votes")
    assert refused.value.status == 400 and refused.value.field == "ranking"
