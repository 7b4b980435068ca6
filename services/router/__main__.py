"""python -m services.router — settings from VPR_ROUTER_* env vars; serves until SIGTERM."""

from __future__ import annotations

import asyncio
import logging

from services.router.config import RouterSettings
from services.router.server import SERVICE_NAMES, create_server
from services.runtime import configure_logging, serve_until_signal, start_metrics

log = logging.getLogger("services.router")


async def run(settings: RouterSettings) -> None:
    router, port = create_server(settings)
    await router.start()
    metrics_port = start_metrics(settings)
    log.info("router listening on %s:%d (metrics %s), cities: %s", settings.host, port, metrics_port,
             ", ".join(router.registry.cities()) or "none yet")
    await serve_until_signal(router.server, router.health, SERVICE_NAMES, settings.grace_s)
    await router.close()


def main() -> None:
    settings = RouterSettings()
    configure_logging(settings.log_level)
    asyncio.run(run(settings))


if __name__ == "__main__":
    main()
