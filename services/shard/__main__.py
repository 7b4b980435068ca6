"""python -m services.shard — settings from VPR_SHARD_* env vars; serves until SIGTERM."""

from __future__ import annotations

import asyncio
import logging

from services.runtime import configure_logging, serve_until_signal, start_metrics
from services.shard.config import ShardSettings
from services.shard.server import SERVICE_NAMES, create_server

log = logging.getLogger("services.shard")


async def run(settings: ShardSettings) -> None:
    shard, port = create_server(settings)
    await shard.start()
    metrics_port = start_metrics(settings)
    log.info("shard %s listening on %s:%d (metrics %s, ready %s)", settings.city, settings.host, port,
             metrics_port, shard.servicer.ready)
    await serve_until_signal(shard.server, shard.health, SERVICE_NAMES, settings.grace_s)
    await shard.close()


def main() -> None:
    settings = ShardSettings()
    configure_logging(settings.log_level)
    asyncio.run(run(settings))


if __name__ == "__main__":
    main()
