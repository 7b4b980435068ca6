"""The shard's gRPC server and the background work around it (store watcher, idle unload, registration)."""

from __future__ import annotations

import asyncio
import logging
import time

from vpr.cluster.discovery import ShardAnnouncer
from services.runtime import create_grpc_server, set_serving
from services.shard.config import ShardSettings
from services.shard.servicer import ShardServicer
from vpr.errors import VPRError
from vpr.v1 import shard_pb2, shard_pb2_grpc

log = logging.getLogger(__name__)

SERVICE_NAMES = [shard_pb2.DESCRIPTOR.services_by_name["Shard"].full_name]
NOT_READY_RETRY_S = 1.0  # how often a shard without a published gallery looks again


class ShardServer:
    """A started shard: `await start()`, then `await stop(grace_s)` (or runtime.serve_until_signal + close)."""

    def __init__(self, settings: ShardSettings, server, port: int, health, servicer: ShardServicer):
        self.settings = settings
        self.server = server
        self.port = port
        self.health = health
        self.servicer = servicer
        self.address = settings.advertise_address or f"{settings.host}:{port}"
        self.announcer = (ShardAnnouncer(settings.registry_redis_url, settings.registry_prefix, settings.city,
                                         self.address, settings.registry_ttl_s)
                          if settings.registry_redis_url else None)
        self._tasks: list[asyncio.Task] = []
        self._serving = False

    async def start(self) -> None:
        # grpc's HealthServicer starts "" as SERVING; say NOT_SERVING before the port answers anything.
        await set_serving(self.health, SERVICE_NAMES, False)
        await self.server.start()
        await self._become_ready()
        self._tasks.append(asyncio.create_task(self._maintain(), name=f"shard {self.settings.city} maintenance"))

    async def _become_ready(self) -> bool:
        """SERVING (and registered, so routers find it) only once the gallery is ready."""
        if not self.servicer.ready:
            try:
                await self.servicer.prepare()
            except VPRError as error:
                log.warning("%s: not ready yet: %s", self.settings.city, error)
                return False
        if not self._serving:
            self._serving = True
            await set_serving(self.health, SERVICE_NAMES, True)
            if self.announcer:
                self.announcer.start()
        return True

    def _tick_s(self) -> float:
        ticks = [t for t in (self.settings.watch_interval_s, self.settings.idle_unload_s / 4) if t > 0]
        if not self._serving:
            ticks.append(NOT_READY_RETRY_S)
        return min(ticks) if ticks else 3600.0

    async def _maintain(self) -> None:
        """Watch CURRENT (every watch_interval_s) and unload when idle; never lets an error end the loop."""
        last_watch = time.monotonic()
        while True:
            await asyncio.sleep(self._tick_s())
            try:
                if not await self._become_ready():
                    continue
                if self.settings.watch_interval_s > 0 and time.monotonic() - last_watch >= self.settings.watch_interval_s * 0.99:
                    last_watch = time.monotonic()
                    await self.servicer.check_current()
                self.servicer.check_idle()
            except Exception:  # noqa: BLE001 - a bad poll must not stop the watcher
                log.exception("%s: maintenance failed", self.settings.city)

    async def close(self) -> None:
        """After the gRPC server stopped: background tasks, registration, search threads."""
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        if self.announcer:
            await self.announcer.stop()
        self.servicer.close()

    async def stop(self, grace_s: float | None = None) -> None:
        """NOT_SERVING (routers' health-checked channels stop sending), finish in-flight rpcs within grace, close."""
        await set_serving(self.health, SERVICE_NAMES, False)
        await self.server.stop(self.settings.grace_s if grace_s is None else grace_s)
        await self.close()


def create_server(settings: ShardSettings, *, clock=time.monotonic, before_search=None) -> tuple[ShardServer, int]:
    """A shard bound to settings.host:port (0 picks one), not started yet: `await shard.start()`.

    `clock` and `before_search` are test seams (idle unloading without sleeping; slow or faulty replicas).
    """
    servicer = ShardServicer(settings, clock=clock, before_search=before_search)

    def register(server) -> list[str]:
        shard_pb2_grpc.add_ShardServicer_to_server(servicer, server)
        return SERVICE_NAMES

    server, port, health = create_grpc_server(settings, "shard", register)
    return ShardServer(settings, server, port, health, servicer), port
