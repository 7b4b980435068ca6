"""The embedder tests' servers: settings for a small, one-thread replica, and started replicas stopped after."""

from __future__ import annotations

import pytest

from services.embedder.config import EmbedderSettings
from services.embedder.server import create_server
from services.settings import load_settings

LONG_SIDE = 128  # the root conftest's `model`, which the tests compare a replica with


@pytest.fixture
def settings_for(tmp_path):
    def make(**overrides):
        fields = {
            "engine": "torch",
            "input_long_side": LONG_SIDE,
            "long_sides": (),
            "threads": 1,
            "decode_workers": 1,
            "grace_s": 0,
            "onnx_cache_dir": tmp_path / "onnx-cache",
            **overrides,
        }
        return load_settings(EmbedderSettings, **fields)

    return make


@pytest.fixture
def start_embedder(loop, settings_for):
    """start(**settings) -> started EmbedderServer; load=False leaves it listening but NOT_SERVING."""
    started = []

    def start(load: bool = True, **overrides):
        settings = settings_for(**overrides)

        async def make():
            embedder = create_server(settings)
            await (embedder.start() if load else embedder.listen())
            return embedder

        embedder = loop.run(make(), timeout=120)
        started.append(embedder)
        return embedder

    yield start
    for embedder in started:
        loop.run(embedder.stop(0))
