"""Wire the embedder together: settings -> gRPC server (NOT_SERVING) -> model, backend, probe -> SERVING.

    embedder = create_server(settings)      # bound to a port, nothing loaded yet
    await embedder.start()                  # listen, then load + probe in a thread; SERVING when done
    ...
    await embedder.stop(grace_s)            # NOT_SERVING, drain in-flight rpcs, stop the batcher

The lifecycle is services.runtime.GrpcService's; balancers send nothing until the backend has passed its
probe against eager torch.
"""

from __future__ import annotations

import asyncio
import logging

import grpc

from services.embedder.backends import InferenceBackend, ProbeReport, build_backend, probe_backend
from services.embedder.batcher import MicroBatcher
from services.embedder.cache import descriptor_cache
from services.embedder.config import EmbedderSettings
from services.embedder.servicer import EmbedderServicer
from services.runtime import GrpcService
from vpr.forward import TorchForward
from vpr.v1 import embedder_pb2, embedder_pb2_grpc

log = logging.getLogger(__name__)

SERVICE_NAME = embedder_pb2.DESCRIPTOR.services_by_name["Embedder"].full_name  # "vpr.v1.Embedder"


def load_backend(settings: EmbedderSettings) -> tuple[InferenceBackend, TorchForward, ProbeReport]:
    """Model + backend, probed against eager torch (BackendProbeError when they disagree). Blocking."""
    model = settings.descriptor.load_model()
    backend, reference = build_backend(
        settings.engine, model, threads=settings.threads, onnx_cache_dir=settings.onnx_cache_dir
    )
    report = probe_backend(backend, reference, settings.probe_min_cosine)
    log.info(
        "backend %s serves %s: probe cosine %.6f on shapes %s, %.1f ms/image",
        backend.name,
        backend.model_id,
        report.min_cosine,
        report.shapes,
        report.seconds_per_image * 1000,
    )
    return backend, reference, report


class EmbedderServer(GrpcService):
    """The embedder: listens NOT_SERVING, loads and probes the backend off the event loop, then SERVING."""

    tier = "embedder"
    service_names = [SERVICE_NAME]

    def __init__(self, settings: EmbedderSettings):
        self.servicer = EmbedderServicer(
            max_images_per_request=settings.max_images_per_request,
            max_pixels=settings.max_pixels,
            cache=descriptor_cache(settings),
        )
        super().__init__(settings)

    def register(self, server: grpc.aio.Server) -> None:
        embedder_pb2_grpc.add_EmbedderServicer_to_server(self.servicer, server)

    async def prepare(self) -> ProbeReport:
        """Load and probe off the event loop (health keeps answering), then attach and go SERVING."""
        settings = self.settings
        backend, reference, report = await asyncio.to_thread(load_backend, settings)
        batcher = MicroBatcher(
            backend.run,
            backend=backend.name,
            max_batch=settings.max_batch,
            max_wait_ms=settings.max_wait_ms,
            max_queue=settings.max_queue,
            decode_workers=settings.decode_workers,
            seconds_per_image=report.seconds_per_image,
        )
        # the spec's scales, each pass on the backend itself: a re-ranked query's descriptor and local
        # features come out of the same passes
        self.servicer.attach(
            backend,
            batcher,
            settings.descriptor.embedder(model=reference.model, forward=backend),
            threads=settings.threads,
            local_features=settings.local_features,
        )
        await self.set_serving(True)
        return report

    async def start(self) -> ProbeReport:
        await self.listen()
        return await self.prepare()

    async def release(self) -> None:
        if self.servicer.batcher is not None:
            self.servicer.batcher.close()
        self.servicer.close()
        await self.servicer.cache.close()


def create_server(settings: EmbedderSettings) -> EmbedderServer:
    """A bound, not yet started embedder server; health NOT_SERVING until `prepare` succeeds."""
    return EmbedderServer(settings)
