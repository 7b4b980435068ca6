"""What every gRPC tier shares: JSON logs, metrics, health, the service lifecycle, errors on the wire.

Kept in one place so that a servicer contains only its own rpcs (ENGINEERING.md example 5):
metrics and request logging are interceptors here, never sprinkled through handlers.

    class ShardServer(GrpcService):          # a tier: its servicer, what "ready" means, what runs beside it
        async def prepare(self): ...         # load; `await self.set_serving(True)` once ready
    sys.exit(run_tier(ShardSettings, create_server))   # the tier's __main__

The lifecycle is the same in every tier: the port opens NOT_SERVING (orchestrators see a live process
that balancers send nothing), `prepare` loads what the tier needs and says SERVING, and on SIGTERM the
tier says NOT_SERVING, drains in-flight rpcs for `grace_s`, then stops its background tasks.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
import time
import uuid
from collections.abc import Awaitable, Callable

import grpc
from google.protobuf import any_pb2
from google.protobuf.message import DecodeError
from google.rpc import code_pb2, error_details_pb2, status_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio
from grpc_reflection.v1alpha import reflection
from grpc_status import rpc_status
from prometheus_client import Counter, Histogram, start_http_server

from services.settings import ServiceSettings, add_config_argument, settings_or_exit
from vpr.cluster.request_id import REQUEST_ID, REQUEST_ID_HEADER
from vpr.errors import CorruptFileError, NotFoundError, VPRError

log = logging.getLogger(__name__)

RPC_REQUESTS = Counter("vpr_rpc_requests_total", "gRPC requests handled", ["tier", "method", "code"])
RPC_LATENCY = Histogram(
    "vpr_rpc_latency_seconds",
    "gRPC handler latency",
    ["tier", "method"],
    buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10),
)


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": round(record.created, 3),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
            "request_id": REQUEST_ID.get(),
        }
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def configure_logging(level: str = "INFO") -> None:
    """JSON lines on stderr; only a tier's __main__ calls this."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    logging.basicConfig(level=level, handlers=[handler], force=True)


class _Undecodable:
    """A request whose bytes its message type could not parse. grpc answers a deserializer's exception with
    UNKNOWN, which reads as a crash of ours; the interceptor refuses this stand-in as INVALID_ARGUMENT instead."""

    def __init__(self, error: DecodeError):
        self.error = error


def _tolerant(deserializer):
    if deserializer is None:
        return None

    def parse(data: bytes):
        try:
            return deserializer(data)
        except DecodeError as error:
            return _Undecodable(error)

    return parse


class ObservabilityInterceptor(grpc.aio.ServerInterceptor):
    """Request id from metadata (or a new one), request count and latency per rpc and status; a request that is
    not a valid protobuf of the method's type is refused here, before any handler sees it."""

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
                if isinstance(request, _Undecodable):
                    await abort(
                        context,
                        grpc.StatusCode.INVALID_ARGUMENT,
                        f"{method}: the request is not a valid protobuf message ({request.error})",
                    )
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

        return grpc.unary_unary_rpc_method_handler(
            observed,
            request_deserializer=_tolerant(handler.request_deserializer),
            response_serializer=handler.response_serializer,
        )


def create_grpc_server(settings: ServiceSettings, tier: str, register: Callable[[grpc.aio.Server], None]):
    """A grpc.aio server with limits, interceptors, health and reflection (not started); `register(server)`
    adds the tier's servicers. Returns (server, port, health servicer)."""
    options = [
        ("grpc.max_receive_message_length", settings.max_message_bytes),
        ("grpc.max_send_message_length", settings.max_message_bytes),
    ]
    server = grpc.aio.server(interceptors=[ObservabilityInterceptor(tier)], options=options)
    register(server)
    health = health_aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    address = f"{settings.host}:{settings.port}"
    tls = settings.tls
    port = server.add_secure_port(address, tls.server_credentials()) if tls else server.add_insecure_port(address)
    if port == 0:
        raise OSError(f"cannot bind {settings.host}:{settings.port}")
    return server, port, health


def create_health_server(settings: ServiceSettings, health) -> tuple[grpc.aio.Server | None, int | None]:
    """The plaintext probe port (settings.health_port), serving the main server's `health` servicer and
    nothing else, so it says what the tier's own port says; (None, None) when not configured."""
    if settings.health_port is None:
        return None, None
    server = grpc.aio.server()
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    port = server.add_insecure_port(f"{settings.host}:{settings.health_port}")
    if port == 0:
        raise OSError(f"cannot bind the health port {settings.host}:{settings.health_port}")
    return server, port


class GrpcService:
    """One tier's server and its lifecycle. Subclasses set `tier` and `service_names`, register their
    servicers in `register`, load in `prepare` (then `await self.set_serving(True)`), run background work
    with `every`, and release what they hold in `release`."""

    tier = ""
    service_names: list[str] = []

    def __init__(self, settings: ServiceSettings):
        self.settings = settings
        self.server, self.port, self.health = create_grpc_server(settings, self.tier, self.register)
        self.health_server, self.health_port = create_health_server(settings, self.health)
        reflection.enable_server_reflection(
            [*self.service_names, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME],
            self.server,
        )
        self.tasks: list[asyncio.Task] = []

    def register(self, server: grpc.aio.Server) -> None:
        raise NotImplementedError

    async def prepare(self) -> None:
        """Load what serving needs; say SERVING when ready (a tier may become ready later, on its own)."""
        await self.set_serving(True)

    async def release(self) -> None:
        """After the server stopped and the background tasks ended: close what the tier holds."""

    async def set_serving(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ["", *self.service_names]:
            await self.health.set(name, status)

    async def listen(self) -> None:
        # grpc's HealthServicer reports "" as SERVING from the outset: say NOT_SERVING before the port opens.
        await self.set_serving(False)
        await self.server.start()
        log.info("%s listening on %s:%d (NOT_SERVING until ready)", self.tier, self.settings.host, self.port)
        if self.health_server is not None:
            await self.health_server.start()
            log.info("%s health (plaintext, probes only) on %s:%d", self.tier, self.settings.host, self.health_port)

    async def start(self) -> None:
        await self.listen()
        await self.prepare()

    def every(self, interval_s: float | Callable[[], float], work: Callable[[], Awaitable[object]], name: str) -> None:
        """Run `work` every `interval_s` (a number, or a function asked before each sleep) until close;
        an exception is logged and never ends the loop."""

        async def loop() -> None:
            while True:
                await asyncio.sleep(interval_s() if callable(interval_s) else interval_s)
                try:
                    await work()
                except Exception:  # noqa: BLE001 - one failed round must not end the loop
                    log.exception("%s: %s failed", self.tier, name)

        self.tasks.append(asyncio.create_task(loop(), name=f"{self.tier} {name}"))

    async def close(self) -> None:
        """After the gRPC server stopped: background tasks, then what the tier holds."""
        for task in self.tasks:
            task.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        self.tasks.clear()
        await self.release()

    async def stop(self, grace_s: float | None = None) -> None:
        """NOT_SERVING (health-checked channels stop sending), finish in-flight rpcs within grace, close."""
        await self.set_serving(False)
        await self.server.stop(self.settings.grace_s if grace_s is None else grace_s)
        if self.health_server is not None:
            await self.health_server.stop(0)
        await self.close()


def stop_on_signals(loop: asyncio.AbstractEventLoop, stop: asyncio.Event) -> None:
    """SIGTERM and SIGINT set `stop`. The loop's own handlers are Unix-only (Windows' loops raise
    NotImplementedError), so elsewhere a plain signal handler hands the event to the loop's thread."""
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, stop.set)
        except NotImplementedError:
            signal.signal(sig, lambda *_: loop.call_soon_threadsafe(stop.set))


async def serve(service: GrpcService) -> None:
    """Listen, prepare, and serve until SIGTERM/SIGINT, then drain. Signals count from the start, so a
    SIGTERM during a long load still drains and exits; an error while preparing ends the tier."""
    stop = asyncio.Event()
    stop_on_signals(asyncio.get_running_loop(), stop)
    await service.listen()
    preparing = asyncio.create_task(service.prepare())
    stopping = asyncio.create_task(stop.wait())
    done, _ = await asyncio.wait({preparing, stopping}, return_when=asyncio.FIRST_COMPLETED)
    if preparing in done and preparing.exception() is not None:
        stopping.cancel()
        await service.server.stop(0)
        await service.close()
        raise preparing.exception()
    await stopping
    preparing.cancel()
    log.info("draining for %.1fs", service.settings.grace_s)
    await service.stop()


def run_tier(
    settings_class: type[ServiceSettings],
    create: Callable[[ServiceSettings], GrpcService],
    argv: list[str] | None = None,
) -> int:
    """A tier's whole __main__: `--config PATH` from `argv`, settings (exit 2 naming each bad variable or file
    key), JSON logs, /metrics, serve. Exit 0 after a drain, 3 when the tier refused to serve (a model that fails
    its probe, a gallery of another model)."""
    parser = argparse.ArgumentParser(prog=f"python -m services.{settings_class.section}")
    add_config_argument(parser)
    settings = settings_or_exit(settings_class, parser.parse_args(argv).config)
    configure_logging(settings.log_level)
    metrics_port = start_metrics(settings)
    if metrics_port is not None:
        log.info("metrics on http://%s:%d/metrics", settings.host, metrics_port)

    async def created_and_served() -> None:  # a grpc.aio server belongs to the loop it is created in
        await serve(create(settings))

    try:
        asyncio.run(created_and_served())
    except (VPRError, RefusedToServe) as error:
        log.error("refusing to serve: %s", error)
        return 3
    return 0


class RefusedToServe(RuntimeError):
    """A tier found at start that what it would serve is wrong (e.g. a backend disagreeing with torch)."""


def start_metrics(settings: ServiceSettings) -> int | None:
    """Prometheus /metrics on its own port; returns the port."""
    if settings.metrics_port is None:
        return None
    server, _ = start_http_server(settings.metrics_port, addr=settings.host)
    return server.server_port


# -- errors on the wire ------------------------------------------------------------------------------------
# Domain errors -> gRPC codes, first match wins. The field travels in google.rpc.BadRequest details, so a
# client (the gateway) reads it instead of parsing the message.
MAX_STATUS_MESSAGE = 2000  # characters of a status message; see abort
STATUS_BY_ERROR = (
    (NotFoundError, grpc.StatusCode.NOT_FOUND),
    (CorruptFileError, grpc.StatusCode.DATA_LOSS),
    (VPRError, grpc.StatusCode.INVALID_ARGUMENT),  # InputError, ModelMismatchError
)


def status_for(error: VPRError) -> grpc.StatusCode:
    return next(code for kind, code in STATUS_BY_ERROR if isinstance(error, kind))


def error_status(code: grpc.StatusCode, message: str, field: str | None = None) -> grpc.Status:
    """A status whose details carry `field` as a google.rpc.BadRequest field violation."""
    details = []
    if field:
        violation = error_details_pb2.BadRequest.FieldViolation(field=field, description=message)
        detail = any_pb2.Any()
        detail.Pack(error_details_pb2.BadRequest(field_violations=[violation]))
        details.append(detail)
    return rpc_status.to_status(status_pb2.Status(code=getattr(code_pb2, code.name), message=message, details=details))


async def abort(
    context: grpc.aio.ServicerContext,
    code: grpc.StatusCode,
    message: str,
    field: str | None = None,
    trailing_metadata: tuple = (),
) -> None:
    """End the rpc with `code` and `message`, the field in the rich details when known."""
    if len(message) > MAX_STATUS_MESSAGE:
        # The message travels twice in the trailers (grpc-message and the rich details), and trailers over
        # grpc's 16 KiB limit reach the client as a RESOURCE_EXHAUSTED of their own: echoing a 10 kB city name
        # back would hide the refusal it explains.
        message = f"{message[:MAX_STATUS_MESSAGE]}... ({len(message) - MAX_STATUS_MESSAGE} more characters)"
    status = error_status(code, message, field)
    await context.abort(code, message, trailing_metadata=tuple(trailing_metadata) + tuple(status.trailing_metadata))


async def abort_for(context: grpc.aio.ServicerContext, error: VPRError) -> None:
    """The one mapping of a domain error to the rpc's status."""
    await abort(context, status_for(error), error.describe(), error.field)
