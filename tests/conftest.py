"""Fixtures several folders share: the pretrained model (loaded once), an asyncio loop thread for gRPC servers,
and the gateway's session cluster (embedder, a shard per city, router) that the gateway and web tests search.

Folder-specific fixtures live beside their tests: tests/library/conftest.py (benchmark data, image records) and
tests/gateway/conftest.py (the databases and the `gw` app). Plain helpers are in tests/support/.
"""

import json
import os

import pytest
from hypothesis import settings

from tests.support.gateway import CITY_CENTRES, CLUSTER_LONG_SIDES, Cluster

# The property tests draw the same examples on every run, so that the suite's verdict depends on the change,
# not on luck; VPR_TEST_EXPLORE=1 draws fresh ones (and a failure found that way becomes a plain test).
settings.register_profile("suite", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile("explore" if os.environ.get("VPR_TEST_EXPLORE") == "1" else "suite")


@pytest.fixture(scope="session")
def model():
    """The real pretrained default model, at a small input size so store tests run quickly."""
    from vpr.models import load_model

    return load_model(input_long_side=128)


@pytest.fixture(scope="module")
def loop():
    """An asyncio loop in a thread, for starting grpc.aio servers and clients from sync tests."""
    from tests.support.cluster import LoopThread

    thread = LoopThread()
    yield thread
    thread.close()


@pytest.fixture(scope="session")
def gateway_cluster(tmp_path_factory):
    from services.embedder.config import EmbedderSettings
    from services.embedder.server import create_server as create_embedder
    from services.router.config import RouterSettings
    from services.settings import load_settings
    from services.shard.config import ShardSettings
    from tests.support.cluster import LoopThread
    from tests.support.gateway import publish_tiny_gallery
    from vpr.cluster.clients import BlockingEmbedderClient
    from vpr.gallery.store import GalleryStore

    loop = LoopThread()
    root = tmp_path_factory.mktemp("gateway-cluster")
    # Multi-scale, as served by default (320+512 there), at small sizes so that the suite stays quick.
    settings = load_settings(
        EmbedderSettings,
        engine="torch",
        input_long_side=64,
        long_sides=CLUSTER_LONG_SIDES,
        threads=1,
        decode_workers=1,
        grace_s=0,
        onnx_cache_dir=root / "onnx",
    )

    async def start_embedder():
        server = create_embedder(settings)
        await server.start()
        return server

    embedder = loop.run(start_embedder(), timeout=180)
    embedder_addr = f"127.0.0.1:{embedder.port}"

    store = GalleryStore(root / "gallery")
    with BlockingEmbedderClient(embedder_addr, timeout_s=60) as client:
        items, model_id, dim = publish_tiny_gallery(store, root / "images", client)

    # input_long_side and long sides as the embedder has them: a re-ranking shard loads the same model
    # (same model id).
    shards = [
        loop.start_shard(
            ShardSettings(
                store_root=store.root,
                city=city,
                watch_interval_s=0,
                grace_s=0,
                input_long_side=64,
                long_sides=CLUSTER_LONG_SIDES,
                rerank_prepare=True,
            )
        )
        for city in CITY_CENTRES
    ]
    for shard, _ in shards:
        shard.servicer.wait_local_features(timeout_s=120)
    shards_file = root / "shards.json"
    shards_file.write_text(
        json.dumps({"shards": [{"city": c, "addresses": [a]} for c, (_, a) in zip(CITY_CENTRES, shards)]})
    )

    router, router_addr = loop.start_router(RouterSettings(shards_file=shards_file, grace_s=0, cache_memory_entries=0))
    yield Cluster(loop, embedder_addr, router_addr, store.root, model_id, dim, items)
    loop.run(router.stop(0))
    for shard, _ in shards:
        loop.run(shard.stop(0))
    loop.run(embedder.stop(0))
    loop.close()


# The hostile-input suites, counted into the summary table: how many bad inputs were tried, and how many of
# them the product refused or handled as it should (a test passed).
HOSTILE_SUITES = {
    "tests/gateway/test_hostile_uploads.py": "HTTP uploads, parameters and names",
    "tests/router/test_grpc_malformed.py": "malformed and oversized gRPC messages",
    "tests/library/test_parsers_properties.py": "parser properties (hypothesis)",
}


def pytest_runtest_logreport(report):
    suite = HOSTILE_SUITES.get(report.nodeid.split("::")[0])
    if suite and report.when == "call":
        from tests.support.report import tally

        tally("bad inputs", suite, report.outcome)


def pytest_terminal_summary(terminalreporter):
    from tests.support.report import tables

    for table in tables():
        terminalreporter.write_line(table)
