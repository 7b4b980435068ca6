"""Shard registration in Redis: shards announce `city → address` with a TTL, routers read them.

One key per replica, `<prefix><city>:<address>`, holding {"city", "address"} and set with an
expiry that each heartbeat renews: a shard that dies (even by SIGKILL) drops out of the
registry within one TTL, without anyone having to clean up after it. Both sides of the
scheme live here so that they cannot drift apart.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time

import redis.asyncio as aioredis
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff

log = logging.getLogger(__name__)


def connect_redis(url: str, timeout_s: float = 0.5) -> aioredis.Redis:
    """A client that fails fast: no hidden retries, short timeouts (callers decide what a failure means)."""
    return aioredis.Redis.from_url(
        url,
        socket_timeout=timeout_s,
        socket_connect_timeout=timeout_s,
        retry=Retry(NoBackoff(), 0),
        retry_on_timeout=False,
    )


class RateLimitedLog:
    """At most one warning per `interval_s` for a recurring failure (Redis down, a shard gone)."""

    def __init__(self, logger: logging.Logger, interval_s: float = 30.0, clock=time.monotonic):
        self.logger = logger
        self.interval_s = interval_s
        self.clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, topic: str, message: str, *args) -> None:
        now = self.clock()
        last = self._last.get(topic)
        if last is not None and now - last < self.interval_s:
            self._suppressed[topic] = self._suppressed.get(topic, 0) + 1
            return
        suppressed = self._suppressed.pop(topic, 0)
        self._last[topic] = now
        suffix = f" ({suppressed} similar suppressed)" if suppressed else ""
        self.logger.warning(message + suffix, *args)


def registration_key(prefix: str, city: str, address: str) -> str:
    return f"{prefix}{city}:{address}"


class ShardAnnouncer:
    """Keeps one shard replica registered: SET key EX ttl every ttl/3 until stopped."""

    def __init__(self, url: str, prefix: str, city: str, address: str, ttl_s: float):
        self.redis = connect_redis(url)
        self.key = registration_key(prefix, city, address)
        self.value = json.dumps({"city": city, "address": address})
        self.ttl_ms = max(1, int(ttl_s * 1000))
        self.interval_s = ttl_s / 3
        self._warn = RateLimitedLog(log)
        self._task: asyncio.Task | None = None

    async def announce(self) -> bool:
        try:
            await self.redis.set(self.key, self.value, px=self.ttl_ms)
            return True
        except Exception as error:  # noqa: BLE001 - any Redis failure: keep serving, try again next beat
            self._warn.warning("announce", "cannot register %s in Redis: %s", self.key, error)
            return False

    async def _beat(self) -> None:
        while True:
            await self.announce()
            await asyncio.sleep(self.interval_s)

    def start(self) -> None:
        if self._task is not None:
            return
        self._task = asyncio.create_task(self._beat(), name=f"announce {self.key}")

    async def stop(self) -> None:
        """Stop the heartbeat and remove the key, so routers drop this replica at once."""
        if self._task:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        try:
            await self.redis.delete(self.key)
        except Exception as error:  # noqa: BLE001 - the key expires by itself anyway
            log.info("could not deregister %s (%s); it expires by itself", self.key, error)
        await self.redis.aclose()


async def read_registrations(redis: aioredis.Redis, prefix: str) -> list[tuple[str, str]]:
    """Every live (city, address) registration under `prefix`; raises on Redis errors."""
    keys = [key async for key in redis.scan_iter(match=f"{prefix}*", count=500)]
    if not keys:
        return []
    found = []
    for raw in await redis.mget(keys):
        if raw is None:  # expired between SCAN and MGET
            continue
        try:
            entry = json.loads(raw)
            found.append((str(entry["city"]), str(entry["address"])))
        except (ValueError, KeyError, TypeError):
            log.warning("ignoring a malformed shard registration: %r", raw[:200])
    return sorted(set(found))
