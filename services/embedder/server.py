"""Wire the embedder together: settings -> gRPC server (NOT_SERVING) -> model, backend, probe -> SERVING.

    embedder = create_server(settings)      # bound to a port, nothing loaded yet
    await embedder.start()                  # listen, then load + probe in a thread; SERVING when done
    ...
    await embedder.stop(grace_s)            # NOT_SERVING, drain in-flight rpcs, stop the batcher

The port opens before the model is loaded so that orchestrators see a live process whose health is
NOT_SERVING (not ready) rather than a refused connection, and balancers send it nothing until the
backend has passed its probe.
"""

from __future__ import annotations

import asyncio
import logging
from typing import NamedTuple

import grpc

from services.embedder.backends import InferenceBackend, ProbeReport, build_backend, probe_backend
from services.embedder.batcher import MicroBatcher
from services.embedder.config import EmbedderSettings
from services.embedder.servicer import EmbedderServicer
from services.runtime import create_grpc_server, serve_until_signal, set_serving
from vpr.embedding import ImageEmbedder
from vpr.models import load_model
from vpr.v1 import embedder_pb2, embedder_pb2_grpc

log = logging.getLogger(__name__)

TIER = "embedder"
SERVICE_NAME = embedder_pb2.DESCRIPTOR.services_by_name["Embedder"].full_name  # "vpr.v1.Embedder"


def load_backend(settings: EmbedderSettings) -> tuple[InferenceBackend, ImageEmbedder, ProbeReport]:
    """Model + backend, probed against eager torch (BackendProbeError when they disagree). Blocking."""
    overrides = {"input_long_side": settings.input_long_side} if settings.input_long_side else {}
    model = load_model(settings.model_name, settings.checkpoint, **overrides)
    backend, reference = build_backend(settings.backend, model, threads=settings.threads,
                                       max_batch=settings.max_batch, onnx_cache_dir=settings.onnx_cache_dir)
    report = probe_backend(backend, reference, settings.probe_min_cosine)
    log.info("backend %s serves %s: probe cosine %.6f on shapes %s, %.1f ms/image", backend.name,
             backend.model_id, report.min_cosine, report.shapes, report.seconds_per_image * 1000)
    return backend, reference, report


def multi_scale_model(backend: InferenceBackend, model, long_sides: tuple[int, ...]):
    """The replica's descriptor as a vpr.multiscale.MultiScaleModel: the model at each long side (its own
    input size when none are set), each pass run by the backend's engine, so that a re-ranked query's
    descriptor and local features come out of the same passes (vpr.rerank.embed_with_local_features)."""
    from vpr.forward import OnnxForward, TorchForward
    from vpr.multiscale import MultiScaleModel
    forward = backend if isinstance(backend, OnnxForward) else TorchForward(model)
    return MultiScaleModel(model, long_sides or (model.input_long_side,), forward)


class EmbedderServer(NamedTuple):
    server: grpc.aio.Server
    port: int
    health: object  # grpc_health aio HealthServicer
    servicer: EmbedderServicer
    settings: EmbedderSettings

    async def start(self) -> ProbeReport:
        await self.listen()
        return await self.load()

    async def listen(self) -> None:
        # grpc's HealthServicer starts with "" = SERVING; say NOT_SERVING before the port opens.
        await set_serving(self.health, [SERVICE_NAME], False)
        await self.server.start()
        log.info("embedder listening on %s:%d (NOT_SERVING until the backend is probed)",
                 self.settings.host, self.port)

    async def load(self) -> ProbeReport:
        """Load and probe off the event loop (health keeps answering), then attach and go SERVING."""
        settings = self.settings
        backend, reference, report = await asyncio.to_thread(load_backend, settings)
        batcher = MicroBatcher(backend.run, backend=backend.name, max_batch=settings.max_batch,
                               max_wait_ms=settings.max_wait_ms, max_queue=settings.max_queue,
                               decode_workers=settings.decode_workers, seconds_per_image=report.seconds_per_image)
        self.servicer.attach(backend, batcher, multi_scale_model(backend, reference.model, settings.long_sides),
                             threads=settings.threads)
        await set_serving(self.health, [SERVICE_NAME], True)
        return report

    async def stop(self, grace_s: float | None = None) -> None:
        await set_serving(self.health, [SERVICE_NAME], False)
        await self.server.stop(self.settings.grace_s if grace_s is None else grace_s)
        self.close()

    def close(self) -> None:
        if self.servicer.batcher is not None:
            self.servicer.batcher.close()
        self.servicer.close()


def create_server(settings: EmbedderSettings) -> EmbedderServer:
    """A bound, not yet started embedder server; health NOT_SERVING until `load` succeeds."""
    servicer = EmbedderServicer(max_images_per_request=settings.max_images_per_request,
                                max_pixels=settings.max_pixels)

    def register(server: grpc.aio.Server) -> list[str]:
        embedder_pb2_grpc.add_EmbedderServicer_to_server(servicer, server)
        return [SERVICE_NAME]

    server, port, health = create_grpc_server(settings, TIER, register)
    return EmbedderServer(server, port, health, servicer, settings)


async def serve(settings: EmbedderSettings) -> None:
    """Run until SIGTERM/SIGINT, then drain. Raises BackendProbeError when the backend fails its probe."""
    embedder = create_server(settings)
    await embedder.listen()
    # Signals are handled from the start, so a SIGTERM during a long load or export still exits cleanly.
    serving = asyncio.create_task(serve_until_signal(embedder.server, embedder.health, [SERVICE_NAME],
                                                     settings.grace_s, on_stop=embedder.close))
    loading = asyncio.create_task(embedder.load())
    done, _ = await asyncio.wait({serving, loading}, return_when=asyncio.FIRST_COMPLETED)
    if loading in done and loading.exception() is not None:
        serving.cancel()
        await embedder.server.stop(0)
        embedder.close()
        raise loading.exception()
    await serving
    if not loading.done():
        loading.cancel()
