"""Gallery refresh (vpr.refresh) against a real HTTP panorama source on 127.0.0.1: what is new is fetched,
only it is embedded, newer captures replace older ones, and a refresh killed midway leaves the old version
serving. The cluster half (searches running through a router while a refresh publishes) is in
tests/router/test_refresh_cluster.py."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.support.panorama_server import add, served_city, source_at
from vpr.descriptor import DescriptorSpec
from vpr.errors import InputError, NotFoundError
from vpr.refresh import GallerySource, list_source, read_source, write_source

CITY = "turin"
LONG_SIDES = "128"  # the CLI's --long-sides: a child process computes the same descriptor as this module
CROPS = 7


@pytest.fixture(scope="module")
def embedder():
    return DescriptorSpec(long_sides=(int(LONG_SIDES),)).embedder()


@pytest.fixture
def served(tmp_path, embedder):
    with served_city(tmp_path, embedder, CITY) as served:
        yield served


def panoramas_of(api, version: str | None = None) -> dict[str, str]:
    gallery = api.store.open(CITY, version)
    return dict(zip(gallery.items.column("pano_id").to_pylist(), gallery.items.column("date").to_pylist()))


def crop_path(api, key: str, version: str | None = None) -> str:
    gallery = api.store.open(CITY, version)
    return gallery.items.item(gallery.items.position_of(key))["path"]


def test_a_refresh_adds_the_new_panoramas_and_replaces_older_captures(served, embedder):
    api, server, catalogue = served
    before = api.store.current_version(CITY)
    assert api.refresh(CITY).version is None  # nothing new: no version published
    assert api.store.current_version(CITY) == before
    add(catalogue, 10, "2021-03", 1000.0)  # a new place
    add(catalogue, 11, "2021-03", 2000.0)  # another
    add(catalogue, 12, "2021-04", 100.0, pano_id="p1")  # p1's place captured again, later, under its id
    add(catalogue, 13, "2021-04", 203.0, 1.5)  # 3.4 m from p2: a new capture of p2's place under a new id
    embedded = embedder.images_embedded
    report = api.refresh(CITY)
    assert report.listed == 6 and report.fetched == 4 and not report.failed
    assert report.added == ["p1", "p10", "p11", "p13"] and report.retired == ["p1", "p2"]
    assert embedder.images_embedded - embedded == 4 * CROPS  # only the new captures' crops
    assert api.store.current_version(CITY) == report.version != before
    assert panoramas_of(api) == {"p0": "2020-05", "p1": "2021-04", "p10": "2021-03", "p11": "2021-03", "p13": "2021-04"}
    assert api.store.manifest(CITY)["count"] == 5 * CROPS
    # p1 holds the new capture's descriptors, from new crop files; the old version's files are untouched
    gallery = api.store.open(CITY)
    new_crop, old_crop = crop_path(api, "p1_0"), crop_path(api, "p1_0", before)
    assert new_crop != old_crop and os.path.exists(old_crop)
    stored = gallery.descriptors(np.array([gallery.items.position_of("p1_0")]))[0]
    np.testing.assert_allclose(stored, embedder.embed_files([new_crop])[0], atol=1e-5)
    assert not np.allclose(stored, embedder.embed_files([old_crop])[0], atol=1e-3)
    assert api.refresh(CITY).version is None  # the same listing again: nothing new
    add(catalogue, 14, "2019-01", 5000.0, pano_id="p10")  # an older capture under a known id is no news
    assert api.refresh(CITY).version is None and panoramas_of(api)["p10"] == "2021-03"


def test_a_source_is_checked_and_a_city_without_one_says_how_to_set_it(served, tmp_path):
    api, server, _ = served
    with pytest.raises(InputError, match="metadata_url must be an http"):
        GallerySource("ids.txt", "http://x/meta.json", "http://x/{pano_id}.jpg")
    api.build("milan", panoramas=tmp_path / "ingested" / "panoramas.csv")
    with pytest.raises(NotFoundError, match="vpr gallery source milan"):
        api.refresh("milan")
    with pytest.raises(NotFoundError, match="rome"):
        write_source(api.store, "rome", source_at(server.base))  # no such city
    listing = tmp_path / "ids.txt"
    listing.write_text("# ids\np1,2021-01\n\np2\np1,2022-01\n")
    assert list_source(source_at(server.base, str(listing))) == [("p1", "2022-01"), ("p2", "")]
    listing.write_text("p1,2021,extra\n")
    with pytest.raises(InputError, match="line 1"):
        list_source(source_at(server.base, str(listing)))
    with pytest.raises(InputError, match="HTTP 404"):
        list_source(source_at(server.base, f"{server.base}/no-such-listing"))
    (api.store.city_dir(CITY) / "source.json").write_text(json.dumps({"ids": "x", "metadata_urll": "y"}))
    with pytest.raises(InputError, match="unknown key 'metadata_urll'"):
        read_source(api.store, CITY)


def test_a_refresh_killed_midway_leaves_the_old_version_serving_and_the_next_one_resumes(served):
    api, server, catalogue = served
    before = api.store.current_version(CITY)
    for seed in range(20, 26):
        add(catalogue, seed, "2021-06", 500.0 * seed)
    server.image_delay_s = 0.4  # slow enough that the kill lands while images are still arriving
    command = [sys.executable, "-m", "vpr.cli", "--store", str(api.store.root), "--long-sides", LONG_SIDES]
    child = subprocess.Popen(
        [*command, "--quiet", "gallery", "refresh", CITY], stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    work = api.store.city_dir(CITY) / "refresh"
    deadline = time.monotonic() + 90
    while not any(len(p.read_text().splitlines()) >= 3 for p in work.glob("*/panoramas.csv")):
        assert child.poll() is None, child.stdout.read().decode()
        assert time.monotonic() < deadline, "the refresh fetched nothing in 90 s"
        time.sleep(0.05)
    os.kill(child.pid, signal.SIGKILL)
    child.wait(10)
    assert api.store.current_version(CITY) == before
    assert set(panoramas_of(api)) == {"p0", "p1", "p2"}  # intact: opening verifies every checksum
    server.image_delay_s = 0.0
    images_before = sum(n for path, n in server.hits.items() if path.startswith("/pano/"))
    report = api.refresh(CITY)
    images_fetched = sum(n for path, n in server.hits.items() if path.startswith("/pano/")) - images_before
    assert report.added == [f"p{seed}" for seed in range(20, 26)] and report.version != before
    assert images_fetched <= 6 - 2  # the killed run's finished downloads were kept
