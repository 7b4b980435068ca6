"""The router's gRPC server and its background refreshes (registry membership, shard Info)."""

from __future__ import annotations

import asyncio
import logging

from services.router.cache import make_cache
from services.router.config import RouterSettings
from services.router.hedging import LatencyTracker
from services.router.registry import ShardRegistry
from services.router.servicer import RouterServicer
from services.runtime import create_grpc_server, set_serving
from vpr.v1 import router_pb2, router_pb2_grpc

log = logging.getLogger(__name__)

SERVICE_NAMES = [router_pb2.DESCRIPTOR.services_by_name["Router"].full_name]


class RouterServer:
    """A router: `await start()` (reads the registry, asks every shard for Info, then SERVING), `await stop()`."""

    def __init__(self, settings: RouterSettings, server, port: int, health, servicer: RouterServicer):
        self.settings = settings
        self.server = server
        self.port = port
        self.health = health
        self.servicer = servicer
        self.registry = servicer.registry
        self._tasks: list[asyncio.Task] = []

    async def start(self) -> None:
        # grpc's HealthServicer starts "" as SERVING; say NOT_SERVING before the port answers anything.
        await set_serving(self.health, SERVICE_NAMES, False)
        await self.server.start()
        await self.registry.refresh_membership()
        await self.registry.refresh_info()
        self._tasks = [asyncio.create_task(self._every(self.settings.registry_refresh_s,
                                                       self.registry.refresh_membership), name="registry refresh"),
                       asyncio.create_task(self._every(self.settings.info_refresh_s, self.registry.refresh_info),
                                           name="shard info refresh")]
        # Ready once the registry was read: a missing shard shows in coverage, it does not block the router.
        await set_serving(self.health, SERVICE_NAMES, True)

    @staticmethod
    async def _every(interval_s: float, work) -> None:
        while True:
            await asyncio.sleep(interval_s)
            try:
                await work()
            except Exception:  # noqa: BLE001 - one failed refresh must not end the loop
                log.exception("router refresh failed")

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        await self.registry.close()
        await self.servicer.cache.close()

    async def stop(self, grace_s: float | None = None) -> None:
        await set_serving(self.health, SERVICE_NAMES, False)
        await self.server.stop(self.settings.grace_s if grace_s is None else grace_s)
        await self.close()


def create_server(settings: RouterSettings) -> tuple[RouterServer, int]:
    """A router bound to settings.host:port (0 picks one), not started yet: `await router.start()`."""
    tracker = LatencyTracker(settings.hedge_window, settings.hedge_min_samples, settings.hedge_percentile,
                             settings.hedge_min_delay_s, settings.hedge_enabled)
    servicer = RouterServicer(settings, ShardRegistry(settings), make_cache(settings), tracker)

    def register(server) -> list[str]:
        router_pb2_grpc.add_RouterServicer_to_server(servicer, server)
        return SERVICE_NAMES

    server, port, health = create_grpc_server(settings, "router", register)
    return RouterServer(settings, server, port, health, servicer), port
