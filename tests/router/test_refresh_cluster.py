"""A gallery refresh through a real cluster (a shard and a router as gRPC servers): searches keep running
while it publishes, none fails, and once `refresh` has returned every answer comes from the new version,
which finds the new panoramas."""

from __future__ import annotations

import json
import threading

import pytest

from services.router.config import RouterSettings
from services.settings import load_settings
from services.shard.config import ShardSettings
from tests.support.panorama_server import add, served_city
from vpr.api import VPR
from vpr.descriptor import DescriptorSpec

CITY = "turin"
LONG_SIDES = "128"  # the shard serves the descriptor the test's embedder computes


@pytest.fixture(scope="module")
def embedder():
    return DescriptorSpec(long_sides=(int(LONG_SIDES),)).embedder()


def test_a_refresh_publishes_through_the_cluster_while_searches_run(loop, tmp_path, embedder):
    with served_city(tmp_path, embedder, CITY) as (local, server, catalogue):
        shard, shard_address = loop.start_shard(
            load_settings(
                ShardSettings,
                store_root=local.store.root,
                city=CITY,
                long_sides=LONG_SIDES,
                engine="torch",
                verify_model=False,
                watch_interval_s=0.2,
                grace_s=0,
            )
        )
        shards_file = tmp_path / "shards.json"
        shards_file.write_text(json.dumps({"shards": [{"city": CITY, "addresses": [shard_address]}]}))
        router, router_address = loop.start_router(load_settings(RouterSettings, shards_file=shards_file, grace_s=0))
        cluster = VPR(local.store.root, progress=False, embedder=embedder, router=router_address)
        query = local.store.open(CITY).items.item(0)["path"]  # a crop of p0, always in the gallery
        answers, failures, stop = [], [], threading.Event()

        def search_until_stopped():
            while not stop.is_set():
                try:
                    [predictions] = cluster.search([query], k=3)
                    answers.append(predictions[0].pano_id if predictions else None)
                except Exception as error:  # noqa: BLE001 - every failure is the test's finding
                    failures.append(repr(error))

        try:
            searcher = threading.Thread(target=search_until_stopped)
            searcher.start()
            for seed in range(10, 14):
                add(catalogue, seed, "2021-03", 1000.0 * seed)
            before = len(answers)
            report = cluster.refresh(CITY)
            during = len(answers) - before
            items = cluster.store.open(CITY).items
            [[first]] = cluster.search([items.item(items.position_of("p12_3"))["path"]], k=1)
            stop.set()
            searcher.join(30)
        finally:
            stop.set()
            loop.run(router.stop(0))
            loop.run(shard.stop(0))
    assert report.added == ["p10", "p11", "p12", "p13"] and report.version
    assert not failures and during >= 3, (failures, during)
    assert set(answers) == {"p0"}  # every search answered, with the right place
    assert first.pano_id == "p12"  # the router serves the new version as soon as refresh has returned
