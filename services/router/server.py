"""The router's gRPC server and its background refreshes (registry membership, shard Info)."""

from __future__ import annotations

import logging

import grpc

from services.router.cache import make_cache
from services.router.config import RouterSettings
from services.router.hedging import LatencyTracker
from services.router.registry import ShardRegistry
from services.router.servicer import RouterServicer
from services.runtime import GrpcService
from vpr.v1 import router_pb2, router_pb2_grpc

log = logging.getLogger(__name__)

SERVICE_NAMES = [router_pb2.DESCRIPTOR.services_by_name["Router"].full_name]


class RouterServer(GrpcService):
    """A router: `await start()` (reads the registry, asks every shard for Info, then SERVING), `await stop()`."""

    tier = "router"
    service_names = SERVICE_NAMES

    def __init__(self, settings: RouterSettings):
        tracker = LatencyTracker(
            settings.hedge_window,
            settings.hedge_min_samples,
            settings.hedge_percentile,
            settings.hedge_min_delay_s,
            settings.hedge_enabled,
        )
        self.servicer = RouterServicer(settings, ShardRegistry(settings), make_cache(settings), tracker)
        self.registry = self.servicer.registry
        super().__init__(settings)

    def register(self, server: grpc.aio.Server) -> None:
        router_pb2_grpc.add_RouterServicer_to_server(self.servicer, server)

    async def prepare(self) -> None:
        await self.registry.refresh_membership()
        await self.registry.refresh_info()
        self.every(self.settings.registry_refresh_s, self.registry.refresh_membership, "registry refresh")
        self.every(self.settings.info_refresh_s, self.registry.refresh_info, "shard info refresh")
        # Ready once the registry was read: a missing shard shows in coverage, it does not block the router.
        await self.set_serving(True)
        log.info("router serving, cities: %s", ", ".join(self.registry.cities()) or "none yet")

    async def release(self) -> None:
        await self.registry.close()
        await self.servicer.cache.close()


def create_server(settings: RouterSettings) -> RouterServer:
    """A router bound to settings.host:port (0 picks one), not started yet: `await router.start()`."""
    return RouterServer(settings)
