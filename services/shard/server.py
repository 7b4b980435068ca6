"""The shard's gRPC server and the background work around it (store watcher, idle unload, registration)."""

from __future__ import annotations

import logging
import time

import grpc

from services.runtime import GrpcService
from services.shard.config import ShardSettings
from services.shard.servicer import ShardServicer
from vpr.cluster.discovery import ShardAnnouncer
from vpr.errors import InputError, ModelMismatchError, VPRError
from vpr.v1 import shard_pb2, shard_pb2_grpc

log = logging.getLogger(__name__)

SERVICE_NAMES = [shard_pb2.DESCRIPTOR.services_by_name["Shard"].full_name]
NOT_READY_RETRY_S = 1.0  # how often a shard without a published gallery looks again


class ShardServer(GrpcService):
    """A shard: `await start()`, then `await stop(grace_s)`. SERVING (and registered, so routers find it)
    only once its gallery is ready; until a gallery is published it keeps looking."""

    tier = "shard"
    service_names = SERVICE_NAMES

    def __init__(self, settings: ShardSettings, *, clock=time.monotonic, before_search=None):
        self.servicer = ShardServicer(settings, clock=clock, before_search=before_search)
        super().__init__(settings)
        self.address = settings.advertise_address or f"{settings.host}:{self.port}"
        self.announcer = (
            ShardAnnouncer(
                settings.registry_redis_url,
                settings.registry_prefix,
                settings.city,
                self.address,
                settings.registry_ttl_s,
            )
            if settings.registry_redis_url
            else None
        )
        self._serving = False
        self._last_watch = time.monotonic()

    def register(self, server: grpc.aio.Server) -> None:
        shard_pb2_grpc.add_ShardServicer_to_server(self.servicer, server)

    async def prepare(self) -> None:
        """Ready now if the gallery is; a gallery of another model than the spec's ends the shard."""
        await self._become_ready()
        self.every(self._tick_s, self._maintain, "maintenance")

    async def _become_ready(self) -> bool:
        if not self.servicer.ready:
            try:
                await self.servicer.prepare()
            except ModelMismatchError:
                raise
            except InputError as error:
                if error.field == "partition":  # the shard's partition setting does not fit the city: ends it too
                    raise
                log.warning("%s: not ready yet: %s", self.settings.city, error)
                return False
            except VPRError as error:
                log.warning("%s: not ready yet: %s", self.settings.city, error)
                return False
        if not self._serving:
            self._serving = True
            await self.set_serving(True)
            if self.announcer:
                self.announcer.start()
        return True

    def _tick_s(self) -> float:
        grace_s = self.settings.previous_grace_s / 4 if self.settings.partition is not None else 0
        ticks = [t for t in (self.settings.watch_interval_s, self.settings.idle_unload_s / 4, grace_s) if t > 0]
        if not self._serving:
            ticks.append(NOT_READY_RETRY_S)
        return min(ticks) if ticks else 3600.0

    async def _maintain(self) -> None:
        """Become ready, watch CURRENT (every watch_interval_s) and unload when idle."""
        if not await self._become_ready():
            return
        watch_s = self.settings.watch_interval_s
        if watch_s > 0 and time.monotonic() - self._last_watch >= watch_s * 0.99:
            self._last_watch = time.monotonic()
            await self.servicer.check_current()
        self.servicer.check_idle()
        self.servicer.check_previous()

    async def release(self) -> None:
        if self.announcer:
            await self.announcer.stop()
        self.servicer.close()


def create_server(settings: ShardSettings, *, clock=time.monotonic, before_search=None) -> ShardServer:
    """A shard bound to settings.host:port (0 picks one), not started yet: `await shard.start()`.

    `clock` and `before_search` are test seams (idle unloading without sleeping; slow or faulty replicas).
    """
    return ShardServer(settings, clock=clock, before_search=before_search)
