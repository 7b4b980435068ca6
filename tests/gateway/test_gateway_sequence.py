"""Sequence search over HTTP: `sequence=true` on /api/v1/search, through the real embedder, router and shards
of the test cluster, and the SDK's `sequence=True`.

The tiny galleries keep their build order (no `seq` column), so a drive through Turin's items in that
order, each frame being the item's own image, must come back item by item.
"""

from __future__ import annotations

import pytest

from tests.support.gateway import CITY_CENTRES
from vpr.sdk import Client, GatewayError
from vpr.sequence import DEFAULT_LENGTH


def frames(gw, indices):
    return [gw.query_image("turin", i) for i in indices]


def test_a_sequence_comes_back_frame_by_frame_with_sequence_scores(gw):
    user = gw.user()
    shots = frames(gw, [2, 3, 4, 5])
    response = gw.search(user, [data for data, _ in shots], num_preds_per_query=3, sequence="true", sequence_length=4)
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["parameters"]["sequence"] == {
        "length": 4,
        "min_speed": 0.5,
        "max_speed": 2.0,
        "pixels": "auto",
        "pixel_weight": 0.25,
    }
    assert len(body["results"]) == 4
    for entry, (_, item) in zip(body["results"], shots):
        assert sorted(entry["coverage"]["answered"]) == sorted(CITY_CENTRES)
        predictions = entry["predictions"]
        assert predictions[0]["item_key"] == item["key"]
        scores = [p["sequence_score"] for p in predictions]
        assert None not in scores and scores == sorted(scores, reverse=True)
    # Without sequence=true the same files are single images: no sequence score.
    single = gw.search(user, [data for data, _ in shots[:1]], num_preds_per_query=3).json()
    assert single["parameters"]["sequence"] is None
    assert all(p["sequence_score"] is None for p in single["results"][0]["predictions"])


@pytest.mark.parametrize(
    "params, field",
    [
        ({"sequence": "maybe"}, "sequence"),
        ({"sequence": "true", "sequence_length": "0"}, "sequence_length"),
        ({"sequence": "true", "sequence_length": "x"}, "sequence_length"),
        ({"sequence": "true", "min_speed": "3", "max_speed": "2"}, "min_speed"),
        ({"sequence": "true", "max_speed": "nan"}, "max_speed"),
        ({"sequence": "true", "ranking": "voting"}, "ranking"),
        ({"sequence": "true", "async": "true"}, "async"),
        ({"sequence": "true", "pixels": "maybe"}, "pixels"),
        ({"sequence": "true", "pixel_weight": "0"}, "pixel_weight"),
        ({"sequence": "true", "pixel_weight": "1.5"}, "pixel_weight"),
        ({"sequence": "true", "pixel_weight": "half"}, "pixel_weight"),
        # The test galleries were published without thumbnails: "on" is refused by the shards, which
        # shows the option reaches them through the router.
        ({"sequence": "true", "pixels": "on"}, "pixels"),
    ],
)
def test_bad_sequence_parameters_name_the_field(gw, params, field):
    user = gw.user()
    response = gw.search(user, [data for data, _ in frames(gw, [1, 2])], **params)
    assert response.status_code == 400, response.text
    assert response.json()["error"]["field"] == field


@pytest.mark.parametrize("endpoint", ["/api/v1/search", "/api/v1/searchengine/search/uploadAndProcessSet"])
def test_a_sequence_may_hold_more_files_than_a_batch_of_images(gw, endpoint):
    """max_sequence_files (8 here) over max_files_per_request (4): a drive is not cut into requests."""
    user = gw.user()
    limit, frames_limit = gw.settings.max_files_per_request, gw.settings.max_sequence_files
    assert frames_limit > limit
    shots = frames(gw, range(frames_limit))
    files = [("files", (f"f{i}.jpg", data, "image/jpeg")) for i, (data, _) in enumerate(shots)]
    headers = user.headers
    answered = gw.client.post(endpoint, data={"sequence": "true"}, files=files, headers=headers)
    assert answered.status_code == 200, answered.text
    body = answered.json()
    entries = body["results"] if endpoint == "/api/v1/search" else body
    assert len(entries) == frames_limit
    for many, sequence in ((files[: limit + 1], "false"), (files + files[:1], "true")):
        refused = gw.client.post(endpoint, data={"sequence": sequence}, files=many, headers=headers)
        assert refused.status_code == 400 and refused.json()["error"]["field"] == "files", refused.text
        assert f"at most {limit} per request ({frames_limit} with sequence=true)" in refused.json()["error"]["message"]
    schema = gw.client.get("/openapi.json").json()["paths"][endpoint]["post"]["requestBody"]["content"]
    fields = schema["multipart/form-data"]["schema"]["properties"]
    assert max(f.get("maxItems", 0) for f in fields.values()) == frames_limit


def test_the_openapi_schema_documents_the_sequence_parameters(gw):
    schema = gw.client.get("/openapi.json").json()
    body = schema["paths"]["/api/v1/search"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    properties = body["properties"]
    # a boolean, or empty (absent), or repeated (the last counts): services/gateway/openapi.py
    assert properties["sequence"]["anyOf"][0] == {"type": "boolean"}
    assert str(DEFAULT_LENGTH) in properties["sequence_length"]["description"]
    assert {"min_speed", "max_speed", "pixels", "pixel_weight"} <= set(properties)


def test_the_sdk_searches_a_sequence(gw):
    user = gw.user()
    shots = frames(gw, [4, 5, 6])
    client = Client("http://testserver", user.key, http_client=gw.client)
    results = client.search([data for data, _ in shots], k=2, sequence=True, sequence_length=3, speeds=(0.5, 2))
    assert [r.predictions[0].item_key for r in results] == [item["key"] for _, item in shots]
    assert all(p.sequence_score is not None for r in results for p in r.predictions)
    with pytest.raises(GatewayError) as caught:
        client.search([data for data, _ in shots], sequence=True, sequence_length=1000)
    assert caught.value.status == 400 and caught.value.field == "sequence_length"


def test_the_python_api_searches_a_sequence_through_the_cluster(gateway_cluster):
    """VPR(router=...) sends the frames as one router request (ClusterSearcher.search_sequence)."""
    from vpr.api import VPR
    from vpr.cluster.remote import RemoteEmbedder

    shots = [gateway_cluster.items["milan"][i] for i in (1, 2, 3, 4, 5)]
    with RemoteEmbedder(gateway_cluster.embedder_addr) as remote:
        api = VPR(gateway_cluster.store_root, progress=False, embedder=remote, router=gateway_cluster.router_addr)
        results = api.search([path for _, path in shots], k=2, sequence=True)
    assert [r[0].item_key for r in results] == [item["key"] for item, _ in shots]
    assert all(p.sequence_score is not None and p.city == "milan" for r in results for p in r[:1])


def test_the_cli_searches_a_sequence_through_a_served_gateway(gateway_cluster, tmp_path, capsys):
    """`vpr search --sequence --gateway URL`: the SDK over real HTTP (uvicorn), as a user runs it."""
    import json

    from services.gateway.app import create_app
    from tests.library.test_cli import run
    from tests.support.gateway import FakeClock, gateway_settings, serve_app

    settings = gateway_settings(gateway_cluster, f"sqlite:///{tmp_path / 'cli.db'}", tmp_path / "storage")
    app = create_app(settings, clock=FakeClock())
    shots = [gateway_cluster.items["turin"][i] for i in (3, 4, 5)]
    with serve_app(app, settings) as base:
        gateway = app.state.gateway
        with gateway.database.session() as db:
            user = gateway.auth.create_user(db, "cli-user", "a long password")
            _, key = gateway.auth.create_key(db, user.id, "cli")
        code, out, err = run(
            capsys, "search", *[str(path) for _, path in shots], "--gateway", base, "--api-key", key,
            "--sequence", "--sequence-length", "3", "--speeds", "0.5,2", "-k", "2", "--format", "json",
        )  # fmt: skip
    assert code == 0, err
    results = json.loads(out)
    assert [r["predictions"][0]["item_key"] for r in results] == [item["key"] for item, _ in shots]
    assert all(r["predictions"][0]["sequence_score"] is not None for r in results)
