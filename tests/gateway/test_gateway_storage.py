"""Saved predictions never overwrite each other, whatever the client calls its uploads (issue #13: an upload
named `p1.jpg` was saved as `q0_p1.jpg`, and the rank-1 prediction was then written over it). The store on a
real folder, and the same through the API on every database."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.gateway.storage import PredictionStore
from tests.support.gateway import FakeClock

ADVERSARIAL_NAMES = [
    "p1.jpg",
    "q0_p1.jpg",
    "q0_p1.jpg",  # a duplicate
    "q1_p2.JPG",
    "q1.jpg",
    "../../../etc/passwd",
    "..\\..\\boot.ini",
    "/absolute/q2_p1.png",
    "a/../../q0.jpg",
    "",
    ".hidden.jpg",
    "name\x00.jpg",
    "pé ché.webp",
    "x" * 300 + ".jpg",
]


def test_every_saved_file_is_distinct_inside_the_folder_and_holds_its_bytes(tmp_path):
    gallery = []
    for rank in range(1, 4):
        path = tmp_path / "gallery" / f"item{rank}.jpg"
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(f"gallery image {rank}".encode())
        gallery.append(path)
    store = PredictionStore(tmp_path / "predictions", FakeClock())
    folder = store.new_folder(7)
    expected: dict[str, bytes] = {}
    for index, name in enumerate(ADVERSARIAL_NAMES):
        data = f"query {index} named {name!r}".encode()
        expected[store.save_query(folder, index, name, data)] = data
        for rank, path in enumerate(gallery, start=1):
            expected[store.save_prediction(folder, index, rank, str(path))] = path.read_bytes()
    assert len(expected) == len(ADVERSARIAL_NAMES) * (1 + len(gallery))  # no URL twice
    root = (tmp_path / "predictions" / folder).resolve()
    files = sorted(root.iterdir())
    assert len(files) == len(expected)  # and no file twice on disk
    for url, data in expected.items():
        prefix, folder_name, name = url.split("/")
        assert (prefix, folder_name) == ("predictions", folder)
        path = store.resolve(folder, name, 7, is_admin=False)  # what GET /predictions/... serves
        assert path.resolve().parent == root and path.read_bytes() == data, url


def test_an_existing_file_is_never_written_over(tmp_path):
    store = PredictionStore(tmp_path, FakeClock())
    folder = store.new_folder(1)
    store.save_query(folder, 0, "a.jpg", b"first")
    with pytest.raises(FileExistsError):
        store.save_query(folder, 0, "b.jpg", b"second")
    assert (tmp_path / folder / "q0.jpg").read_bytes() == b"first"


def test_a_query_named_like_a_prediction_keeps_its_own_image_through_the_api(gw):
    user = gw.user()
    images = [gw.query_image("turin", 2)[0], gw.query_image("milan", 4)[0], gw.query_image("turin", 6)[0]]
    names = ["p1.jpg", "q0_p1.jpg", "q0_p1.jpg"]
    response = gw.client.post(
        "/api/v1/search",
        headers=user.headers,
        data={"num_preds_per_query": "3", "num_preds_to_save": "2"},
        files=[("files", (name, data, "image/jpeg")) for name, data in zip(names, images)],
    )
    assert response.status_code == 200, response.text
    urls = []
    for entry, name, data in zip(response.json()["results"], names, images):
        assert entry["query"]["name"] == name  # the client's name, as metadata
        assert gw.client.get("/" + entry["query"]["url"], headers=user.headers).content == data
        urls.append(entry["query"]["url"])
        for prediction in [p for p in entry["predictions"] if p["saved"]]:
            city, key = prediction["city"], prediction["item_key"]
            original = next(path for item, path in gw.cluster.items[city] if item["key"] == key)
            assert gw.client.get("/" + prediction["url"], headers=user.headers).content == original.read_bytes()
            urls.append(prediction["url"])
    assert len(urls) == len(set(urls)) == 3 * (1 + 2)
    assert all(Path(url).name.startswith("q") for url in urls)
