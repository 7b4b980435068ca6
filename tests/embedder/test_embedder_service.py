"""The embedder service over real gRPC on ephemeral ports: parity with the library, ONNX export cache,
backpressure, refusals, health and drain, client-side balancing over replicas, settings errors.

Servers run in one asyncio loop thread (tests.support.cluster.LoopThread); the blocking client calls them
from the test thread, the async client from inside the loop. The model runs at input_long_side=128 on
one thread to keep CPU time low. Tests that need the queue to stay full gate the backend on a
threading.Event instead of sleeping.
"""

from __future__ import annotations

import asyncio
import io
import os
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import pytest
from PIL import Image
from prometheus_client import REGISTRY

from services.embedder.backends import BackendProbeError
from services.embedder.batcher import MicroBatcher, QueueFullError
from services.embedder.config import EmbedderSettings
from services.embedder.server import SERVICE_NAME
from services.settings import SettingsError, load_settings
from services.shard.config import ShardSettings
from tests.embedder.conftest import LONG_SIDE
from tests.support.cluster import ROOT, health_status, wait_until
from tests.support.factories import textured_image
from vpr.cluster.channels import channel_target
from vpr.cluster.clients import BlockingEmbedderClient, EmbedderClient, embed_request
from vpr.embedding import Embedder
from vpr.forward import OnnxForward, TorchForward
from vpr.images import decode_image
from vpr.v1 import embedder_pb2, embedder_pb2_grpc

SERVING, NOT_SERVING = 1, 2


def jpeg(pixels: np.ndarray, exif=None) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, "JPEG", quality=92, **({"exif": exif} if exif is not None else {}))
    return buffer.getvalue()


def gps_exif():
    exif = Image.Exif()
    exif[0x8825] = {1: "N", 2: (45.0, 4.0, 12.0), 3: "E", 4: (7.0, 41.0, 24.0)}
    return exif


def cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))


@pytest.fixture
def gate(monkeypatch):
    """An open gate in front of every torch forward pass; close it to hold batches in flight."""
    event = threading.Event()
    event.set()
    original = TorchForward.run

    def gated(self, batch):
        assert event.wait(30), "gate never reopened"
        return original(self, batch)

    monkeypatch.setattr(TorchForward, "run", gated)
    yield event
    event.set()


def rejected_images() -> float:
    return REGISTRY.get_sample_value("vpr_embedder_images_rejected_total", {"backend": "torch"}) or 0


def client_request(images) -> embedder_pb2.EmbedRequest:
    return embed_request(images, None, None)


def sample_images():
    """Two shapes (4:3 landscape, portrait), one with EXIF GPS."""
    return [textured_image(1, 96, 128), textured_image(2, 96, 128), textured_image(3, 160, 120)]


def test_embed_matches_the_library_embedder(start_embedder, model):
    embedder = start_embedder()
    images = sample_images()
    encoded = [jpeg(images[0], gps_exif()), jpeg(images[1]), jpeg(images[2])]
    before = REGISTRY.get_sample_value("vpr_embedder_images_embedded_total", {"backend": "torch"}) or 0
    with BlockingEmbedderClient(f"127.0.0.1:{embedder.port}", timeout_s=30) as client:
        info = client.info()
        result = client.embed(encoded, names=["a.jpg", "b.jpg", "c.jpg"])
        decoded = [decode_image(data).pixels for data in encoded]
        from_pixels = client.embed(decoded, expected_model_id=result.model_id)  # pre-decoded tensors

    reference = Embedder(model)  # conftest's model: the same lite0-gem at 128 px, in process
    expected = reference.embed_pixels(decoded)
    assert result.model_id == reference.model_id == info.model_id
    assert (info.backend, info.input_long_side, info.descriptor_dim) == ("torch", LONG_SIDE, 1280)
    assert result.descriptors.shape == (3, 1280)
    assert cosines(result.descriptors, expected).min() >= 0.999
    assert cosines(from_pixels.descriptors, expected).min() >= 0.999
    assert result.exif_gps[0] == pytest.approx((45.07, 7.69), abs=1e-4)
    assert result.exif_gps[1:] == [None, None]
    after = REGISTRY.get_sample_value("vpr_embedder_images_embedded_total", {"backend": "torch"})
    assert after - before == 6


@pytest.mark.parametrize("backend", ["torch", "onnxruntime"])
def test_multi_scale_replica_serves_the_library_descriptor_with_and_without_local_features(
    start_embedder, model, backend
):
    """VPR_EMBEDDER_LONG_SIDES=128,192: the micro-batched path and the re-ranked-query path (descriptor and
    local features from the same passes) both give vpr.multiscale's descriptor, under its model id."""
    embedder = start_embedder(engine=backend, long_sides="128,192")
    decoded = [decode_image(jpeg(image)).pixels for image in sample_images()]
    with BlockingEmbedderClient(f"127.0.0.1:{embedder.port}", timeout_s=60) as client:
        info = client.info()
        plain = client.embed(decoded)
        reranked = client.embed(decoded, local_features=True)
    library = Embedder(model, (128, 192))
    assert plain.model_id == reranked.model_id == info.model_id == library.model_id == f"{model.model_id}-ms128+192"
    assert list(info.long_sides) == [128, 192] and info.input_long_side == LONG_SIDE
    expected = library.embed_pixels(decoded)
    assert cosines(plain.descriptors, expected).min() >= 0.999
    assert cosines(reranked.descriptors, expected).min() >= 0.999
    assert len(reranked.local.features) == 3 and reranked.local.settings_id == embedder.servicer.extractor.settings_id


def test_local_features_compact_makes_the_query_features_of_the_compact_format(start_embedder, model):
    """VPR_LOCAL_FEATURES=compact: the query's local features come in the compact format's settings (the
    query keeps every cell, full_query), under that format's settings id, which the shards check."""
    from vpr.rerank import LocalFeatureExtractor, settings_for

    embedder = start_embedder(local_features="compact")
    decoded = [decode_image(jpeg(image)).pixels for image in sample_images()[:1]]
    with BlockingEmbedderClient(f"127.0.0.1:{embedder.port}", timeout_s=60) as client:
        reranked = client.embed(decoded, local_features=True)
    compact = LocalFeatureExtractor(Embedder(model), settings_for((), "compact"))
    assert reranked.local.settings_id == compact.settings_id != LocalFeatureExtractor(Embedder(model)).settings_id
    assert embedder.servicer.extractor.settings.storage == "binary" and embedder.servicer.extractor.settings.full_query
    with pytest.raises(SettingsError, match="VPR_LOCAL_FEATURES.*compact.*tiny"):
        load_settings(EmbedderSettings, local_features="tiny")


def test_onnx_backend_passes_the_probe_and_reuses_its_export(loop, start_embedder, model, tmp_path):
    first = start_embedder(engine="onnxruntime")
    backend = first.servicer.backend
    assert isinstance(backend, OnnxForward) and backend.exported
    export = backend.path
    mtime = export.stat().st_mtime_ns
    assert [p.name for p in export.parent.iterdir()] == [export.name]  # no partial file left behind

    images = sample_images()

    async def embed_async(port):  # the async client, inside the loop
        async with EmbedderClient(f"127.0.0.1:{port}", timeout_s=30) as client:
            return await client.embed([jpeg(image) for image in images])

    result = loop.run(embed_async(first.port))
    expected = Embedder(model).embed_pixels([decode_image(jpeg(image)).pixels for image in images])
    assert result.model_id == model.model_id
    assert cosines(result.descriptors, expected).min() >= 0.999
    loop.run(first.stop(0))

    second = start_embedder(engine="onnxruntime")  # a restart: same cache dir, same model id
    assert not second.servicer.backend.exported
    assert second.servicer.backend.path == export and export.stat().st_mtime_ns == mtime


def test_a_backend_that_disagrees_with_torch_is_never_served(loop, start_embedder, monkeypatch):
    monkeypatch.setattr(
        TorchForward,
        "run",
        lambda self, batch: np.random.default_rng(0)
        .standard_normal((len(batch), self.descriptor_dim))
        .astype(np.float32),
    )
    embedder = start_embedder(load=False)
    address = f"127.0.0.1:{embedder.port}"
    with pytest.raises(BackendProbeError, match="disagrees with eager torch"):
        loop.run(embedder.prepare(), timeout=60)
    assert health_status(address, SERVICE_NAME) == NOT_SERVING


def test_full_queue_answers_resource_exhausted_with_retry_after(start_embedder, gate):
    embedder = start_embedder(max_queue=2, max_images_per_request=2, max_batch=2)
    address = f"127.0.0.1:{embedder.port}"
    images = [jpeg(textured_image(seed)) for seed in range(2)]
    batcher = embedder.servicer.batcher
    with BlockingEmbedderClient(address, timeout_s=30, max_retries=0) as client, ThreadPoolExecutor(2) as pool:
        gate.clear()
        held = pool.submit(client.embed, images)  # admitted; its batch waits at the gate
        wait_until(lambda: batcher.depth == 2, what="first request admitted")
        stub = client.stub
        with pytest.raises(grpc.RpcError) as refused:
            stub.Embed(client_request(images[:1]), timeout=5)
        assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "queue full" in refused.value.details()
        trailers = dict(refused.value.trailing_metadata())
        assert int(trailers["retry-after-ms"]) >= 1

        # A retrying client waits out the push-back and gets through once the queue drains.
        with BlockingEmbedderClient(address, timeout_s=30, max_retries=50) as patient:
            rejected = rejected_images()
            retried = pool.submit(patient.embed, images[:1])
            wait_until(lambda: rejected_images() > rejected, what="a rejected attempt")
            gate.set()
            assert retried.result(30).descriptors.shape == (1, 1280)
        assert held.result(30).descriptors.shape == (2, 1280)
    assert batcher.depth == 0
    assert health_status(address, SERVICE_NAME) == SERVING


def test_bad_requests_get_clear_statuses(start_embedder):
    embedder = start_embedder(max_images_per_request=2, max_queue=4, max_pixels=200 * 200, max_message_bytes=64 * 1024)
    good = jpeg(textured_image(5))
    with BlockingEmbedderClient(f"127.0.0.1:{embedder.port}", timeout_s=10) as client:

        def status(*args, **kwargs):
            with pytest.raises(grpc.RpcError) as error:
                client.embed(*args, **kwargs)
            return error.value.code(), error.value.details()

        code, details = status([good, b"definitely not a jpeg"], names=["ok.jpg", "holiday.jpg"])
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "images[1] ('holiday.jpg')" in details
        assert "ok.jpg" not in details

        code, details = status([jpeg(textured_image(6, 300, 300))], names=["huge.jpg"])
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "huge.jpg" in details and "40000" in details

        short = np.zeros((4, 4, 3), np.uint8)
        request = client_request([short])
        request.images[0].pixels.data = b"\0" * 10
        with pytest.raises(grpc.RpcError) as error:
            client.stub.Embed(request, timeout=5)
        assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "10 bytes" in error.value.details()

        code, details = status([good], expected_model_id="someone-elses-model")
        model_id = client.info().model_id
        assert code == grpc.StatusCode.FAILED_PRECONDITION
        assert "someone-elses-model" in details and model_id in details

        code, details = status([good] * 3)
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "limit of 2" in details

        code, details = status([os.urandom(100 * 1024)])  # > max_message_bytes: gRPC's own limit, not retried
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "larger than max" in details

        assert client.embed([good]).descriptors.shape == (1, 1280)  # and the replica still serves


def test_health_goes_serving_after_the_probe_and_stop_drains(loop, start_embedder, gate):
    embedder = start_embedder(load=False)
    address = f"127.0.0.1:{embedder.port}"
    assert health_status(address, SERVICE_NAME) == NOT_SERVING
    with grpc.insecure_channel(address) as channel, pytest.raises(grpc.RpcError) as loading:
        embedder_pb2_grpc.EmbedderStub(channel).Info(embedder_pb2.EmbedderInfoRequest(), timeout=5)
    assert loading.value.code() == grpc.StatusCode.UNAVAILABLE and "loading" in loading.value.details()

    loop.run(embedder.prepare(), timeout=60)
    assert health_status(address, SERVICE_NAME) == SERVING == health_status(address)
    with BlockingEmbedderClient(address, timeout_s=5) as client:
        gate.clear()
        with ThreadPoolExecutor(1) as pool:
            in_flight = pool.submit(client.embed, [jpeg(textured_image(9))])
            wait_until(lambda: embedder.servicer.batcher.depth == 1, what="request in flight")
            stopping = asyncio.run_coroutine_threadsafe(embedder.stop(10), loop.loop)
            wait_until(lambda: health_status(address, SERVICE_NAME) != SERVING, what="NOT_SERVING")
            gate.set()
            assert in_flight.result(30).descriptors.shape == (1, 1280)  # drained, not dropped
            stopping.result(30)
    assert health_status(address) is None  # the port is closed


def test_client_balances_over_serving_replicas_only(start_embedder):
    replicas = [start_embedder(), start_embedder()]
    loading = start_embedder(load=False)  # listening but NOT_SERVING: client-side health checks skip it
    addresses = ",".join(f"127.0.0.1:{e.port}" for e in [*replicas, loading])
    assert channel_target(addresses).startswith("ipv4:127.0.0.1:")
    image = jpeg(textured_image(11))
    with BlockingEmbedderClient(addresses, timeout_s=10) as client:
        for _ in range(16):
            client.embed([image])
    served = [e.servicer.requests_served for e in replicas]
    assert sum(served) == 16 and min(served) >= 4, served
    assert loading.servicer.requests_served == 0


def test_micro_batcher_groups_one_shape_per_batch(loop):
    seen = []

    def run(batch):
        seen.append(batch.shape)
        return np.full((len(batch), 2), batch[:, 0, 0, 0][:, None], np.float32)

    async def scenario():
        batcher = MicroBatcher(run, backend="fake", max_batch=3, max_wait_ms=10_000, max_queue=12, decode_workers=1)
        wide = [np.full((2, 4, 3), i, np.uint8) for i in range(6)]
        tall = [np.full((4, 2, 3), 10 + i, np.uint8) for i in range(3)]
        with batcher.admit(9):
            results = await asyncio.gather(batcher.embed(wide[:4]), batcher.embed(tall), batcher.embed(wide[4:]))
        with pytest.raises(QueueFullError) as full, batcher.admit(13):
            pass
        batcher.close()
        return results, full.value

    (first, second, third), full = loop.run(scenario())
    assert first[:, 0].tolist() == [0, 1, 2, 3] and third[:, 0].tolist() == [4, 5]
    assert second[:, 0].tolist() == [10, 11, 12]
    assert sorted(seen) == sorted([(3, 2, 4, 3), (3, 2, 4, 3), (3, 4, 2, 3)])  # full batches, never mixed
    assert full.retry_after_ms >= 1 and "12 images" in str(full)


def test_settings_errors_name_the_environment_variable(monkeypatch):
    monkeypatch.setenv("VPR_ENGINE", "tensorrt")
    monkeypatch.setenv("VPR_EMBEDDER_MAX_BATCH", "0")
    with pytest.raises(SettingsError) as error:
        load_settings(EmbedderSettings)
    message = str(error.value)
    assert "VPR_ENGINE" in message and "onnxruntime" in message and "'tensorrt'" in message
    assert "VPR_EMBEDDER_MAX_BATCH" in message
    monkeypatch.delenv("VPR_ENGINE")
    monkeypatch.delenv("VPR_EMBEDDER_MAX_BATCH")
    with pytest.raises(SettingsError, match="VPR_MODEL: unknown model 'lite9'"):
        load_settings(EmbedderSettings, model_name="lite9")
    with pytest.raises(SettingsError, match="max_images_per_request .* exceeds max_queue"):
        load_settings(EmbedderSettings, max_queue=4, max_images_per_request=8)
    monkeypatch.setenv("VPR_LONG_SIDES", "320,big")
    with pytest.raises(SettingsError, match="VPR_LONG_SIDES: .*comma-separated pixel counts.*'320,big'"):
        load_settings(EmbedderSettings)
    monkeypatch.setenv("VPR_LONG_SIDES", "320,320")
    with pytest.raises(SettingsError, match="VPR_LONG_SIDES: long sides must be distinct"):
        load_settings(EmbedderSettings)
    monkeypatch.setenv("VPR_LONG_SIDES", " 512 , 320")
    assert load_settings(EmbedderSettings).long_sides == (512, 320)
    monkeypatch.setenv("VPR_LONG_SIDES", "")
    assert load_settings(EmbedderSettings).long_sides == ()  # the model's own input size


def test_old_descriptor_variable_names_still_work_with_a_warning(monkeypatch):
    """The embedder's and the shard's descriptor settings are one spec under one set of names now; the
    per-tier names before it keep working, deprecated, and a bad value is reported under the name given."""
    monkeypatch.setenv("VPR_EMBEDDER_BACKEND", "torch")
    monkeypatch.setenv("VPR_EMBEDDER_LONG_SIDES", "320")
    with pytest.warns(DeprecationWarning, match="VPR_EMBEDDER_BACKEND is deprecated: set VPR_ENGINE"):
        settings = load_settings(EmbedderSettings)
    assert settings.engine == "torch" and settings.long_sides == (320,)
    with pytest.warns(DeprecationWarning):  # one spec: an old name of either tier now sets both
        shard = load_settings(ShardSettings, store_root="/tmp", city="turin")
    assert shard.engine == "torch" and shard.long_sides == (320,)
    monkeypatch.setenv("VPR_SHARD_ENGINE", "torch")
    monkeypatch.setenv("VPR_ENGINE", "onnxruntime")  # the new name wins over an old one
    with pytest.warns(DeprecationWarning, match="VPR_SHARD_ENGINE"):
        assert load_settings(ShardSettings, store_root="/tmp", city="turin").engine == "onnxruntime"
    monkeypatch.delenv("VPR_ENGINE")
    monkeypatch.delenv("VPR_SHARD_ENGINE")
    monkeypatch.setenv("VPR_EMBEDDER_BACKEND", "tensorrt")
    with pytest.raises(SettingsError, match="VPR_EMBEDDER_BACKEND: .*'tensorrt'"), pytest.warns(DeprecationWarning):
        load_settings(EmbedderSettings)


def test_main_exits_with_the_settings_error():
    env = {**os.environ, "VPR_EMBEDDER_THREADS": "lots"}
    result = subprocess.run(
        [sys.executable, "-m", "services.embedder"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2
    assert "VPR_EMBEDDER_THREADS" in result.stderr and "'lots'" in result.stderr


def test_main_serves_until_sigterm_then_drains(tmp_path):
    from tests.support.cluster import free_port

    port = free_port()
    env = {
        **os.environ,
        "VPR_EMBEDDER_PORT": str(port),
        "VPR_ENGINE": "torch",
        "VPR_INPUT_LONG_SIDE": str(LONG_SIDE),
        "VPR_EMBEDDER_THREADS": "1",
        "VPR_EMBEDDER_GRACE_S": "1",
        "VPR_EMBEDDER_ONNX_CACHE_DIR": str(tmp_path),
    }
    process = subprocess.Popen(
        [sys.executable, "-m", "services.embedder"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        address = f"127.0.0.1:{port}"
        wait_until(
            lambda: process.poll() is not None or health_status(address, SERVICE_NAME) == SERVING,
            60,
            what="embedder subprocess SERVING",
        )
        with BlockingEmbedderClient(address, timeout_s=10) as client:
            assert client.embed([jpeg(textured_image(12))]).descriptors.shape == (1, 1280)
        process.terminate()
        assert process.wait(20) == 0
        logs = process.stderr.read()
        assert '"msg": "draining for 1.0s"' in logs and '"level": "ERROR"' not in logs
    finally:
        if process.poll() is None:
            process.kill()
        process.stderr.close()
