"""The gateway's API against a real cluster (embedder, shards, router over gRPC), on SQLite, MariaDB and PostgreSQL.

`gw` (tests/gateway/conftest.py) is one app per database behind FastAPI's TestClient, with a FakeClock.
Each test makes its own users, so tests share the app without sharing state.
"""

from __future__ import annotations

import io
import logging
import math

import numpy as np
import pytest
import sqlalchemy as sa
from PIL import Image
from prometheus_client import REGISTRY

from services.gateway.config import GatewaySettings
from services.gateway.errors import ApiError
from services.gateway.models import SearchRecord
from services.gateway.searching import parse_search_params
from services.settings import load_settings
from tests.support.gateway import CITY_CENTRES, ITEMS_PER_CITY, METRICS_TOKEN
from vpr.geo import haversine_m
from vpr.sdk import Client, GatewayError
from vpr.search import SearchOptions, confidences

THESIS = "/api/v1/searchengine/search/uploadAndProcessSet"


def history(gw, user) -> list[SearchRecord]:
    with gw.gateway.database.session() as db:
        return list(
            db.scalars(sa.select(SearchRecord).where(SearchRecord.user_id == user.id).order_by(SearchRecord.id))
        )


def multipart(fields: list[tuple[str, str, bytes]], disposition: str = "form-data") -> tuple[bytes, str]:
    """A multipart body built by hand, as curl builds it (curl says `attachment` for a non-form-data type)."""
    boundary = "------------------------6bebaf3738e25513"
    parts = []
    for name, filename, data in fields:
        parts.append(
            f'--{boundary}\r\nContent-Disposition: {disposition}; name="{name}"; filename="{filename}"\r\n'
            "Content-Type: image/jpeg\r\n\r\n".encode()
            + data
            + b"\r\n"
        )
    return b"".join(parts) + f"--{boundary}--\r\n".encode(), boundary


# -- POST /api/v1/search ---------------------------------------------------------------------------------
def test_search_returns_typed_predictions_with_the_documented_confidence(gw):
    user = gw.user()
    data, item = gw.query_image("turin", 3)
    response = gw.search(user, [data], num_preds_per_query=5, precision=5)
    assert response.status_code == 200, response.text
    body = response.json()
    [entry] = body["results"]
    assert entry["query"]["id"] == 0 and entry["coverage"]["failed"] == []
    assert sorted(entry["coverage"]["answered"]) == sorted(CITY_CENTRES)
    assert entry["gallery_versions"] == {"turin": "v000001", "milan": "v000001"}
    predictions = entry["predictions"]
    assert len(predictions) == 5
    top = predictions[0]
    assert (top["city"], top["item_key"], top["pano_id"]) == ("turin", item["key"], item["pano_id"])
    assert top["knn_d"] == pytest.approx(0.0, abs=1e-4) and top["cropped_index"] == item["crop_index"]
    assert isinstance(top["lat"], float) and top["lat"] == pytest.approx(item["lat"])
    assert top["metro"].endswith(" Km") and top["poi"]["kind"] == "metro" and top["date"] == "2016-09"
    assert top["pano_path"] == "pano3.jpg" and top["url"].startswith("/api/v1/gallery/turin/items/image?key=")
    assert [p["confidence"] for p in predictions] == confidences([p["knn_d"] for p in predictions])
    assert [p["knn_d"] for p in predictions] == sorted(p["knn_d"] for p in predictions)
    assert set(body["latency_ms"]) >= {"embed_ms", "route_ms", "total_ms"}
    assert "embed;dur=" in response.headers["server-timing"]


def embedder_cache_hits() -> float:
    return REGISTRY.get_sample_value("vpr_embedder_cache_hits_total") or 0  # the cluster's embedder runs in process


def test_a_photo_searched_again_is_not_embedded_again(gw):
    """The embedder answers a photo it has just embedded from its descriptor cache; the answer is the same,
    with another radius too (the router's cache, keyed by the request, misses there)."""
    user = gw.user()
    data = io.BytesIO()
    Image.fromarray(np.full((96, 128, 3), (30, 120, 200), np.uint8)).save(data, "JPEG")  # seen by no other test
    first = gw.search(user, [data.getvalue()], num_preds_per_query=3)
    before = embedder_cache_hits()
    again = gw.search(user, [data.getvalue()], num_preds_per_query=3)
    lat, lng = CITY_CENTRES["turin"]
    wider = gw.search(user, [data.getvalue()], num_preds_per_query=3, center_lat=lat, center_lng=lng, radius=5000)
    assert embedder_cache_hits() - before == 2
    keys = [[p["item_key"] for p in r.json()["results"][0]["predictions"]] for r in (first, again)]
    assert keys[0] == keys[1] and wider.status_code == 200, wider.text


def test_a_circle_and_cities_restrict_the_search(gw):
    user = gw.user()
    data, _ = gw.query_image("turin", 3)
    lat, lng = CITY_CENTRES["milan"]
    body = gw.search(user, [data], num_preds_per_query=20, center_lat=lat, center_lng=lng, radius=300).json()
    [entry] = body["results"]
    assert entry["coverage"]["asked"] == ["milan"]
    assert entry["predictions"] and all(
        haversine_m(lat, lng, p["lat"], p["lng"]) <= 300.01 for p in entry["predictions"]
    )
    only = gw.search(user, [data], num_preds_per_query=20, cities="milan").json()["results"][0]
    assert {p["city"] for p in only["predictions"]} == {"milan"} and len(only["predictions"]) == ITEMS_PER_CITY
    # Empty coordinates count as absent; a radius alone filters nothing.
    loose = gw.search(user, [data], num_preds_per_query=20, center_lat="", center_lng="", radius=50).json()
    assert len(loose["results"][0]["predictions"]) == 2 * ITEMS_PER_CITY


@pytest.mark.parametrize(
    "params, field, allowed",
    [
        ({"precision": 9}, "precision", "0 to 5"),
        ({"num_preds_per_query": 0}, "num_preds_per_query", "1 to 100"),
        ({"num_preds_per_query": "ten"}, "num_preds_per_query", "not an integer"),
        ({"center_lat": 91, "center_lng": 7}, "center_lat", "-90 to 90"),
        ({"radius": -5}, "radius", "more than 0"),
        ({"cities": "Not A City"}, "cities", "lowercase"),
        ({"rerank": "maybe"}, "rerank", "on, off"),
    ],
)
def test_bad_parameters_name_the_field_and_what_is_allowed(gw, params, field, allowed):
    user = gw.user()
    data, _ = gw.query_image()
    response = gw.search(user, [data], **params)
    assert response.status_code == 400
    error = response.json()["error"]
    assert error["field"] == field and allowed in error["message"] and error["code"] == "invalid_argument"


def test_search_parameters_are_the_library_options_and_its_refusals_name_the_http_field():
    """The ranges are vpr.search.SearchOptions' to check: what it accepts is what the router is sent, and what it
    refuses comes back naming the field the client used, in that field's terms (the gateway's own max_k)."""
    settings = load_settings(GatewaySettings, max_k=50, rerank_candidates=30)
    params = parse_search_params(
        {
            "num_predictions": ["7"],
            "precision": ["2"],
            "center_lat": ["45"],
            "center_lng": ["7.5"],
            "radius": ["300"],
            "cities": ["milan,turin,milan"],
            "rerank": ["on"],
            "num_preds_to_save": ["9"],
        },
        settings,
    )
    assert params.options == SearchOptions(
        k=7, center=(45.0, 7.5), radius_m=300.0, cities=("milan", "turin"), precision=2, rerank_k=30
    )
    assert params.save == 7 and params.rerank and params.circle == (45.0, 7.5, 300.0)
    assert parse_search_params({"rerank": ["off"]}, settings).options == SearchOptions(k=settings.default_k)
    for values, field, allowed in [
        ({"num_predictions": ["0"]}, "num_predictions", "1 to 50"),
        ({"num_preds_per_query": ["51"]}, "num_preds_per_query", "1 to 50"),
        ({"precision": ["-1"]}, "precision", "0 to 5"),
        ({"center_lat": ["45"], "center_lng": ["-181"]}, "center_lng", "-180 to 180"),
        ({"center_lat": ["nan"]}, "center_lat", "-90 to 90"),  # alone, still checked
        ({"radius": ["-inf"]}, "radius", "more than 0"),
        ({"radius": ["nan"]}, "radius", "more than 0"),
    ]:
        with pytest.raises(ApiError) as refused:
            parse_search_params(values, settings)
        assert (refused.value.status, refused.value.field) == (400, field) and allowed in refused.value.message


def test_an_unknown_city_is_refused_by_the_router_with_the_list(gw):
    response = gw.search(gw.user(), [gw.query_image()[0]], cities="paris")
    assert response.status_code == 400
    assert response.json()["error"]["field"] == "cities" and "milan, turin" in response.json()["error"]["message"]


def test_limits_files_bytes_and_pixels(gw):
    user = gw.user()
    data, _ = gw.query_image()
    too_many = gw.search(user, [data] * (gw.settings.max_files_per_request + 1))
    assert too_many.status_code == 400 and too_many.json()["error"]["field"] == "files"
    big_file = gw.client.post(
        "/api/v1/search",
        headers=user.headers,
        files=[("files", ("big.jpg", data + b"\0" * gw.settings.max_file_bytes, "image/jpeg"))],
    )
    assert big_file.status_code == 413 and big_file.json()["error"]["field"] == "files[0]"
    oversized = gw.client.post(
        "/api/v1/search",
        headers={**user.headers, "Content-Type": "multipart/form-data; b=x"},
        content=b"x" * (gw.settings.max_request_bytes + 1),
    )
    assert oversized.status_code == 413 and oversized.json()["error"]["code"] == "too_large"
    chunks = (b"x" * 100_000 for _ in range(gw.settings.max_request_bytes // 100_000 + 1))  # no Content-Length
    streamed = gw.client.post(
        "/api/v1/search", content=chunks, headers={**user.headers, "Content-Type": "multipart/form-data; boundary=b"}
    )
    assert streamed.status_code == 413 and streamed.json()["error"]["code"] == "too_large"
    buffer = io.BytesIO()
    Image.new("RGB", (1200, 1000), (90, 120, 30)).save(buffer, "PNG")  # 1.2 MP, over the 1 MP limit
    bomb = gw.search(user, [data, buffer.getvalue()])
    assert bomb.status_code == 400 and bomb.json()["error"]["field"] == "files[1]"
    assert "exceeds the limit" in bomb.json()["error"]["message"]
    garbage = gw.search(user, [b"not an image at all"])
    assert garbage.status_code == 400 and "not a readable image" in garbage.json()["error"]["message"]
    assert gw.client.post("/api/v1/search", headers=user.headers).status_code == 415


def test_a_history_row_for_each_search(gw):
    user = gw.user()
    data, item = gw.query_image("milan", 2)
    gw.search(user, [data, data], num_preds_per_query=4, precision=3, cities="milan,turin")
    gw.client.post(
        f"{THESIS}?uid={user.id}&num_predictions=2",
        headers=user.headers,
        files=[("file[]", ("m.jpg", data, "image/jpeg"))],
    )
    gw.search(user, [b"broken"])  # refused before the cluster: not a search
    gw.search(user, [data], cities="paris")  # refused by the router: a failed search, logged
    rows = history(gw, user)
    assert [(r.endpoint, r.status, r.num_queries) for r in rows] == [
        ("v1", "ok", 2),
        ("thesis", "ok", 1),
        ("v1", "error", 1),
    ]
    first = rows[0]
    assert first.parameters["k"] == 4 and first.parameters["precision"] == 3
    assert first.parameters["cities"] == ["milan", "turin"] and first.parameters["files"] == ["q0.jpg", "q1.jpg"]
    assert first.latency_ms > 0 and first.top_prediction[0]["item_key"] == item["key"]
    assert "paris" in rows[2].error
    listed = gw.client.get("/api/v1/me/searches", headers=user.headers).json()["searches"]
    assert [s["id"] for s in listed] == [r.id for r in reversed(rows)]


# -- saved predictions -----------------------------------------------------------------------------------
def test_saved_predictions_are_for_their_owner_and_admins(gw):
    owner, stranger, admin = gw.user(), gw.user(), gw.user("admin")
    data, item = gw.query_image("turin", 5)
    body = gw.search(owner, [data], num_preds_per_query=5, num_preds_to_save=2).json()
    entry = body["results"][0]
    folder_url = entry["query"]["url"]
    assert folder_url.startswith(f"predictions/{owner.id}_2024-") and folder_url.endswith("/q0.jpg")
    saved = [p for p in entry["predictions"] if p["saved"]]
    assert [p["rank"] for p in saved] == [1, 2] and saved[0]["url"].endswith("/q0_p1.jpg")
    top = gw.client.get("/" + saved[0]["url"], headers=owner.headers)
    assert top.status_code == 200 and top.content == gw.cluster.items["turin"][5][1].read_bytes()
    assert gw.client.get("/" + folder_url, headers=owner.headers).content == data
    assert gw.client.get("/" + folder_url, headers=stranger.headers).status_code == 404
    assert gw.client.get("/" + folder_url, headers=admin.headers).status_code == 200
    assert gw.client.get(f"/predictions/{owner.id}_x/../../etc", headers=owner.headers).status_code == 404
    assert history(gw, owner)[-1].saved_folder == folder_url.split("/")[1]


def test_retention_deletes_old_predictions(gw):
    owner, admin = gw.user(), gw.user("admin")
    data, _ = gw.query_image("milan", 1)
    old = gw.search(owner, [data], num_preds_to_save=1).json()["results"][0]["query"]["url"]
    gw.clock.advance((gw.settings.prediction_retention_days - 1) * 86400)
    recent = gw.search(owner, [data], num_preds_to_save=1).json()["results"][0]["query"]["url"]
    gw.clock.advance(2 * 86400)  # `old` is now past retention, `recent` is not
    swept = gw.client.post("/api/v1/admin/maintenance/sweep", headers=admin.headers).json()
    assert old.split("/")[1] in swept["predictions_removed"]
    assert recent.split("/")[1] not in swept["predictions_removed"]
    assert gw.client.get("/" + old, headers=owner.headers).status_code == 404
    assert gw.client.get("/" + recent, headers=owner.headers).status_code == 200
    assert not (gw.settings.predictions_dir / old.split("/")[1]).exists()


# -- the thesis's endpoint ---------------------------------------------------------------------------------
def test_thesis_request_shape_with_the_glued_api_key(gw):
    user = gw.user()
    data, item = gw.query_image("turin", 1)
    body, boundary = multipart([("file[]", "moleq.jpg", data)], disposition="attachment")
    # The appendix's query string, verbatim but for uid and key: note `num_predictions=10?apiKey=`.
    url = (
        f"{THESIS}?center_lat=&center_lng=&radius=50000&precision=0&uid={user.id}&tot_q=7"
        f"&num_predictions=10?apiKey={user.key}"
    )
    response = gw.client.post(
        url, content=body, headers={"Content-Type": f"application/x-www-form-urlencoded; boundary={boundary}"}
    )
    assert response.status_code == 200, response.text
    [entry] = response.json()
    assert entry["query"] == {"url": "", "id": 0}
    assert len(entry["predictions"]) == 10
    top = entry["predictions"][0]
    assert set(top) >= {
        "pano_path",
        "cropped_index",
        "url",
        "lat",
        "lng",
        "pano_id",
        "year",
        "date",
        "knn_d",
        "confidence",
        "metro",
    }
    assert top["pano_id"] == item["pano_id"] and isinstance(top["confidence"], int)
    assert isinstance(top["cropped_index"], int)
    assert top["lat"] == f"{item['lat']:08.5f}" and top["lng"] == f"{item['lng']:08.5f}"
    assert top["lng"].startswith("07.") and top["knn_d"] == "0.000" and top["year"] == top["date"] == "2016-09"
    assert not top["url"].startswith("/")


def test_thesis_parameters_in_the_form_files_synonyms_and_uid(gw):
    user, other = gw.user(), gw.user()
    data, _ = gw.query_image("milan", 4)
    form = {
        "APIKey": user.key,
        "uid": str(user.id),
        "num_preds_per_query": "3",
        "num_predictions": "7",
        "num_preds_to_save": "1",
        "tot_q": "99",
    }
    files = [("files[]", ("a.jpg", data, "image/jpeg")), ("files[]", ("b.jpg", data, "image/jpeg"))]
    response = gw.client.post(THESIS, data=form, files=files)
    assert response.status_code == 200, response.text
    entries = response.json()
    assert len(entries) == 2 and [e["query"]["id"] for e in entries] == [0, 1]  # tot_q=99 is ignored
    assert all(len(e["predictions"]) == 3 for e in entries)  # num_preds_per_query wins over num_predictions
    assert entries[0]["query"]["url"].startswith(f"predictions/{user.id}_")
    assert entries[0]["predictions"][0]["url"].startswith(f"predictions/{user.id}_")
    mismatch = gw.client.post(f"{THESIS}?uid={other.id}&apiKey={user.key}", files=files[:1])
    assert mismatch.status_code == 403 and mismatch.json()["error"]["field"] == "uid"
    bad = gw.client.post(f"{THESIS}?uid=three&apiKey={user.key}", files=files[:1])
    assert bad.status_code == 400 and bad.json()["error"]["field"] == "uid"


# -- async jobs -------------------------------------------------------------------------------------------
def test_an_async_batch_reports_progress_and_results(gw):
    from tests.support.cluster import wait_until

    user, stranger = gw.user(), gw.user()
    images = [gw.query_image("turin", i)[0] for i in (0, 6)]
    started = gw.search(user, images, num_preds_per_query=3, num_preds_to_save=1, **{"async": "true"})
    assert started.status_code == 202, started.text
    job = started.json()
    assert job["total"] == 2 and started.headers["location"] == job["poll"]
    done = wait_until(
        lambda: (lambda s: s if s["status"] in ("done", "failed") else None)(
            gw.client.get(job["poll"], headers=user.headers).json()
        ),
        30,
        what="job to finish",
    )
    assert done["status"] == "done" and done["done"] == 2 and done["progress"] == 1.0
    assert [r["predictions"][0]["item_key"] for r in done["results"]] == [
        gw.cluster.items["turin"][i][0]["key"] for i in (0, 6)
    ]
    assert [r["query"]["id"] for r in done["results"]] == [0, 1]
    assert done["results"][1]["query"]["url"].endswith("/q1.jpg")
    assert gw.client.get(job["poll"], headers=stranger.headers).status_code == 404
    rows = history(gw, user)
    assert rows[-1].endpoint == "job" and rows[-1].num_queries == 2 and rows[-1].id == done["search_id"]


def test_a_job_whose_replica_stopped_is_reported_lost(gw):
    from services.gateway.models import SearchJob

    user = gw.user()
    with gw.gateway.database.session() as db:
        db.add(
            SearchJob(
                id="f" * 32,
                user_id=user.id,
                created_at=gw.clock(),
                updated_at=gw.clock(),
                status="running",
                total=3,
                done=1,
                results=[],
            )
        )
    assert gw.client.get("/api/v1/search/jobs/" + "f" * 32, headers=user.headers).json()["status"] == "running"
    gw.clock.advance(gw.settings.job_stale_s + 1)
    lost = gw.client.get("/api/v1/search/jobs/" + "f" * 32, headers=user.headers).json()
    assert lost["status"] == "lost" and lost["done"] == 1 and "stopped" in lost["error"]


# -- the SDK ----------------------------------------------------------------------------------------------
def test_the_sdk_returns_the_same_predictions_as_the_raw_call(gw):
    user = gw.user()
    data, _ = gw.query_image("milan", 6)
    raw = gw.search(user, [data], num_preds_per_query=6, precision=4, cities="milan,turin").json()
    client = Client("http://testserver", user.key, http_client=gw.client)
    [result] = client.search([data], k=6, precision=4, cities=["milan", "turin"])
    expected = raw["results"][0]["predictions"]
    assert [(p.rank, p.city, p.item_key, p.knn_d, p.confidence, p.lat, p.lng, p.metro) for p in result.predictions] == [
        (p["rank"], p["city"], p["item_key"], p["knn_d"], p["confidence"], p["lat"], p["lng"], p["metro"])
        for p in expected
    ]
    assert result.coverage.complete and result.gallery_versions == raw["results"][0]["gallery_versions"]
    lat, lng = CITY_CENTRES["turin"]
    [circle] = client.search(data, k=3, center=(lat, lng), radius_m=250)
    assert circle.coverage.asked == ["turin"]
    with pytest.raises(GatewayError) as refused:
        client.search([data], precision=7)
    assert refused.value.status == 400 and refused.value.field == "precision"
    with pytest.raises(GatewayError) as unauthenticated:
        Client("http://testserver", "vpr_00000000_" + "x" * 43, http_client=gw.client).search([data])
    assert unauthenticated.value.status == 401


# -- gallery and model endpoints ---------------------------------------------------------------------------
def test_cities_items_points_and_embed(gw):
    user = gw.user()
    cities = gw.client.get("/api/v1/cities", headers=user.headers).json()["cities"]
    assert [c["city"] for c in cities] == ["milan", "turin"]
    turin = cities[1]
    assert turin["count"] == ITEMS_PER_CITY and turin["version"] == "v000001" and turin["versions"] == ["v000001"]
    assert turin["serving_versions"] == ["v000001"] and turin["shards"][0]["healthy"]
    assert turin["bbox"]["min_lat"] == pytest.approx(CITY_CENTRES["turin"][0])
    # the outline: the hull of the 4×2 grid of items is its 4 corner items (not the edge ones), [lng, lat]
    assert turin["hull"]["type"] == "Polygon"
    ring = turin["hull"]["coordinates"][0]
    assert ring[0] == ring[-1] and len(ring) == 5
    corners = [gw.cluster.items["turin"][i][0] for i in (0, 3, 4, 7)]
    expected = sorted((c["lng"], c["lat"]) for c in corners)
    assert np.allclose(sorted(map(tuple, ring[:-1])), expected, rtol=0, atol=1e-9)
    assert [p["name"] for p in turin["pois"]] == ["Turin Centrale", "Turin Porta"]
    assert turin["model_id"] == gw.cluster.model_id

    item, path = gw.cluster.items["turin"][2]
    image = gw.client.get("/api/v1/gallery/turin/items/image", params={"key": item["key"]}, headers=user.headers)
    assert (
        image.status_code == 200
        and image.content == path.read_bytes()
        and image.headers["content-type"] == "image/jpeg"
    )
    thumb = gw.client.get(
        "/api/v1/gallery/turin/items/thumbnail", params={"key": item["key"], "size": 32}, headers=user.headers
    )
    assert max(Image.open(io.BytesIO(thumb.content)).size) == 32
    missing = gw.client.get("/api/v1/gallery/turin/items/image", params={"key": "nope"}, headers=user.headers)
    assert missing.status_code == 404 and missing.json()["error"]["field"] == "key"

    lat, lng = CITY_CENTRES["turin"]
    points = gw.client.get(
        "/api/v1/gallery/points",
        headers=user.headers,
        params={"min_lat": lat - 0.01, "min_lng": lng - 0.01, "max_lat": lat + 0.01, "max_lng": lng + 0.02},
    ).json()
    assert points["count"] == ITEMS_PER_CITY and {p["city"] for p in points["points"]} == {"turin"}
    upside_down = gw.client.get(
        "/api/v1/gallery/points",
        headers=user.headers,
        params={"min_lat": 46, "min_lng": 7, "max_lat": 45, "max_lng": 8},
    )
    assert upside_down.status_code == 400 and upside_down.json()["error"]["field"] == "min_lat"

    embedded = gw.client.post(
        "/api/v1/embed", headers=user.headers, files=[("files", ("a.jpg", path.read_bytes(), "image/jpeg"))]
    ).json()
    assert embedded["model_id"] == gw.cluster.model_id and embedded["descriptor_dim"] == gw.cluster.descriptor_dim
    vector = np.asarray(embedded["descriptors"][0])
    assert math.isclose(float(np.linalg.norm(vector)), 1.0, rel_tol=1e-4)


# -- observability --------------------------------------------------------------------------------------------
def test_request_ids_travel_to_the_tiers_and_come_back(gw, monkeypatch):
    sent = []  # (tier, metadata) of every gRPC call the gateway makes, as handed to the channel

    def recording(tier, call):
        def wrapper(request, **kwargs):
            sent.append((tier, dict(kwargs.get("metadata") or ())))
            return call(request, **kwargs)

        return wrapper

    engine = gw.gateway.engine
    monkeypatch.setattr(engine.embedder.stub, "Embed", recording("embedder", engine.embedder.stub.Embed))
    monkeypatch.setattr(engine.router.stub, "Search", recording("router", engine.router.stub.Search))
    user = gw.user()
    response = gw.client.post(
        "/api/v1/search",
        headers={**user.headers, "X-Request-ID": "trace-42"},
        files=[("files", ("q.jpg", gw.query_image()[0], "image/jpeg"))],
    )
    assert response.status_code == 200 and response.headers["x-request-id"] == "trace-42"
    assert {tier for tier, _ in sent} == {"embedder", "router"}
    assert all(metadata.get("x-request-id") == "trace-42" for _, metadata in sent)
    generated = gw.client.get("/healthz", headers={"X-Request-ID": "bad id with spaces"}).headers["x-request-id"]
    assert generated != "bad id with spaces" and len(generated) == 32


def test_access_log_redacts_keys_and_cookies(gw, caplog):
    user = gw.user()
    cookie = gw.login(user)
    with caplog.at_level(logging.INFO, logger="services.gateway.access"):
        gw.client.get(f"/api/v1/me?x=1&num_predictions=10?apiKey={user.key}")
        gw.client.get(f"/api/v1/me?APIKey={user.key}")
        gw.client.get("/api/v1/me", headers=cookie)
    lines = [r.getMessage() for r in caplog.records if r.name == "services.gateway.access"]
    assert len(lines) >= 3 and any("[REDACTED]" in line for line in lines)
    token = cookie["Cookie"].split("=", 1)[1]
    assert not any(user.key in line or token in line for line in lines)


def test_health_readiness_metrics_and_docs(gw):
    assert gw.client.get("/healthz").json() == {"status": "ok"}
    ready = gw.client.get("/readyz").json()
    assert ready["router"] == "ok" and ready["embedder"] == "ok" and ready["model_id"] == gw.cluster.model_id
    user = gw.user()
    gw.login(user)
    gw.search(user, [gw.query_image()[0]], num_preds_per_query=1)
    metrics = gw.client.get("/metrics", headers={"Authorization": f"Bearer {METRICS_TOKEN}"}).text
    assert 'vpr_gateway_requests_total{method="POST",route="/api/v1/search",status="200"}' in metrics
    assert "vpr_gateway_request_latency_seconds_bucket" in metrics and "vpr_gateway_upload_bytes_total" in metrics
    assert (
        "vpr_gateway_active_sessions" in metrics and 'vpr_gateway_tier_latency_seconds_count{tier="router"}' in metrics
    )
    assert gw.client.get("/docs").status_code == 200
    assert "/api/v1/searchengine/search/uploadAndProcessSet" in gw.client.get("/openapi.json").json()["paths"]
    unknown = gw.client.get("/no/such/route")
    assert unknown.status_code == 404 and unknown.json()["error"]["code"] == "not_found"
