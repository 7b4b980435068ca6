"""What every gRPC tier shares: settings base, JSON logs, request ids, metrics, health, shutdown.

Kept in one place so that a servicer contains only its own rpcs (ENGINEERING.md example 5):
metrics and request logging are interceptors here, never sprinkled through handlers.
"""

from __future__ import annotations

import asyncio
import json
import logging
import signal
import sys
import time
import uuid
from collections.abc import Callable
from typing import Annotated

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio
from grpc_reflection.v1alpha import reflection
from prometheus_client import Counter, Histogram, start_http_server
from pydantic import BeforeValidator, Field
from pydantic_settings import BaseSettings, NoDecode

from vpr.cluster.request_id import REQUEST_ID, REQUEST_ID_HEADER
from vpr.errors import InputError
from vpr.multiscale import parse_long_sides

log = logging.getLogger(__name__)

RPC_REQUESTS = Counter("vpr_rpc_requests_total", "gRPC requests handled", ["tier", "method", "code"])
RPC_LATENCY = Histogram("vpr_rpc_latency_seconds", "gRPC handler latency", ["tier", "method"],
                        buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10))


def _long_sides(value) -> tuple[int, ...]:
    try:
        return parse_long_sides(value)
    except InputError as error:
        raise ValueError(error.message) from None


# "320,512" in the environment (not JSON): the long sides of a multi-scale descriptor (vpr.multiscale).
LongSides = Annotated[tuple[int, ...], NoDecode, BeforeValidator(_long_sides)]


class ServiceSettings(BaseSettings):
    """Fields every tier has; each tier subclasses with its own env prefix (VPR_SHARD_, ...)."""

    host: str = "127.0.0.1"
    port: int = Field(0, ge=0, le=65535, description="gRPC port; 0 picks a free one")
    metrics_port: int | None = Field(None, ge=0, le=65535, description="Prometheus /metrics; None disables")
    log_level: str = Field("INFO", pattern="^(DEBUG|INFO|WARNING|ERROR)$")
    # gRPC's default is 4 MB; batches of panoramas or descriptors can be larger, so set it on purpose.
    max_message_bytes: int = Field(64 * 1024 * 1024, ge=1024)
    grace_s: float = Field(5.0, ge=0, description="drain time for in-flight rpcs on SIGTERM")


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {"ts": round(record.created, 3), "level": record.levelname, "logger": record.name,
                 "msg": record.getMessage(), "request_id": REQUEST_ID.get()}
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def configure_logging(level: str = "INFO") -> None:
    """JSON lines on stderr; only a tier's __main__ calls this."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    logging.basicConfig(level=level, handlers=[handler], force=True)


class ObservabilityInterceptor(grpc.aio.ServerInterceptor):
    """Request id from metadata (or a new one), request count and latency per rpc and status."""

    def __init__(self, tier: str):
        self.tier = tier

    async def intercept_service(self, continuation, handler_call_details):
        handler = await continuation(handler_call_details)
        if handler is None or handler.unary_unary is None:
            return handler
        method = handler_call_details.method.rsplit("/", 1)[-1]
        incoming = dict(handler_call_details.invocation_metadata or ())
        inner = handler.unary_unary
        tier = self.tier

        async def observed(request, context):
            REQUEST_ID.set(incoming.get(REQUEST_ID_HEADER) or uuid.uuid4().hex)
            started = time.perf_counter()
            code = "OK"
            try:
                return await inner(request, context)
            except asyncio.CancelledError:
                code = "CANCELLED"
                raise
            except Exception:
                code = context.code().name if context.code() else "UNKNOWN"
                raise
            finally:
                if code == "OK" and context.code() not in (None, grpc.StatusCode.OK):
                    code = context.code().name
                RPC_REQUESTS.labels(tier, method, code).inc()
                RPC_LATENCY.labels(tier, method).observe(time.perf_counter() - started)

        return grpc.unary_unary_rpc_method_handler(observed, request_deserializer=handler.request_deserializer,
                                                   response_serializer=handler.response_serializer)


def create_grpc_server(settings: ServiceSettings, tier: str, register: Callable[[grpc.aio.Server], list[str]]):
    """A grpc.aio server with limits, interceptors, health and reflection (not started).

    grpc's HealthServicer reports "" as SERVING from the outset: a tier calls
    `set_serving(health, names, False)` before `start()` and True once it is ready.

    `register(server)` adds the tier's servicers and returns their full service names.
    Returns (server, port, health servicer).
    """
    options = [("grpc.max_receive_message_length", settings.max_message_bytes),
               ("grpc.max_send_message_length", settings.max_message_bytes)]
    server = grpc.aio.server(interceptors=[ObservabilityInterceptor(tier)], options=options)
    names = register(server)
    health = health_aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    reflection.enable_server_reflection([*names, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
                                         reflection.SERVICE_NAME], server)
    port = server.add_insecure_port(f"{settings.host}:{settings.port}")
    if port == 0:
        raise OSError(f"cannot bind {settings.host}:{settings.port}")
    return server, port, health


async def set_serving(health, names: list[str], serving: bool) -> None:
    status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
    for name in ["", *names]:
        await health.set(name, status)


async def serve_until_signal(server: grpc.aio.Server, health, names: list[str], grace_s: float,
                             on_stop: Callable[[], None] | None = None) -> None:
    """Run until SIGTERM/SIGINT: then NOT_SERVING (so balancers drain us), stop with grace."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    log.info("draining for %.1fs", grace_s)
    await set_serving(health, names, False)
    await server.stop(grace_s)
    if on_stop:
        on_stop()


def start_metrics(settings: ServiceSettings) -> int | None:
    """Prometheus /metrics on its own port; returns the port."""
    if settings.metrics_port is None:
        return None
    server, _ = start_http_server(settings.metrics_port, addr=settings.host)
    return server.server_port
