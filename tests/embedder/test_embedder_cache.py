"""The embedder's descriptor cache: a photo sent again is answered without its forward passes, replicas
share what they embedded through a real Redis, and nothing else changes: not the descriptors, the EXIF
positions, the errors, the re-ranked path or a replica of another model."""

from __future__ import annotations

import uuid

import grpc
import numpy as np
import pytest
from prometheus_client import REGISTRY

from tests.embedder.test_embedder_service import gps_exif, jpeg
from tests.support.cluster import PrivateRedis
from tests.support.factories import textured_image
from vpr.cluster.clients import BlockingEmbedderClient


def embedded() -> float:
    return REGISTRY.get_sample_value("vpr_embedder_images_embedded_total", {"backend": "torch"}) or 0


def client_of(embedder) -> BlockingEmbedderClient:
    return BlockingEmbedderClient(f"127.0.0.1:{embedder.port}", timeout_s=30, max_retries=0)


def photos(*seeds: int) -> list[bytes]:
    return [jpeg(textured_image(seed, 96, 128), gps_exif() if seed == 1 else None) for seed in seeds]


def test_a_photo_sent_again_skips_its_forward_pass_and_gets_the_same_answer(start_embedder):
    embedder = start_embedder()
    with client_of(embedder) as client:
        first = client.embed(photos(1, 2))
        before = embedded()
        again = client.embed(photos(2, 3, 1))  # two seen, one new, in another order
        assert embedded() - before == 1
    assert embedder.servicer.images_cached == 2
    assert again.descriptors[0].tobytes() == first.descriptors[1].tobytes()
    assert again.descriptors[2].tobytes() == first.descriptors[0].tobytes()
    assert again.exif_gps[2] == first.exif_gps[0] == pytest.approx((45.07, 7.69), abs=1e-4)
    assert again.exif_gps[:2] == [None, None]


def test_local_features_and_bad_images_are_never_answered_from_the_cache(start_embedder):
    embedder = start_embedder()
    with client_of(embedder) as client:
        client.embed(photos(4))
        reranked = client.embed(photos(4), local_features=True)
        assert len(reranked.local.features) == 1 and embedder.servicer.images_cached == 0
        with pytest.raises(grpc.RpcError) as refused:
            client.embed([*photos(4), b"not an image"], names=["seen.jpg", "broken.jpg"])
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "images[1] ('broken.jpg')" in refused.value.details()


def test_replicas_share_descriptors_through_redis_and_serve_on_without_it(start_embedder, tmp_path):
    redis = PrivateRedis(tmp_path).start()
    try:
        shared = {"cache_redis_url": redis.url, "cache_prefix": f"vpr:test:{uuid.uuid4().hex[:8]}:"}
        first, second = start_embedder(**shared), start_embedder(**shared, cache_retry_s=0.1)
        other_model = start_embedder(**shared, long_sides="128,192")  # another model id: its own entries
        with client_of(first) as a, client_of(second) as b, client_of(other_model) as c:
            made = a.embed(photos(5, 6))
            before = embedded()
            assert b.embed(photos(5, 6)).descriptors.tobytes() == made.descriptors.tobytes()
            assert embedded() == before and second.servicer.images_cached == 2
            c.embed(photos(5))
            assert other_model.servicer.images_cached == 0

            redis.stop()
            errors = REGISTRY.get_sample_value("vpr_embedder_cache_errors_total") or 0
            again = b.embed(photos(5, 7))  # no Redis: embedded afresh, the same descriptor
            assert np.allclose(again.descriptors[0], made.descriptors[0], atol=1e-6)
            assert REGISTRY.get_sample_value("vpr_embedder_cache_errors_total") > errors
            assert second.servicer.images_cached == 2
    finally:
        redis.stop()
