"""Caches of recent answers for a tier's replicas: Redis (shared by the replicas) or an in-process LRU.

The router keeps its answers here (services.router.cache), the embedder its descriptors
(services.embedder.cache). A cache never fails a request: a Redis error counts in the tier's
`errors` counter, is logged (rate-limited), and Redis is skipped for `retry_s` before the next try,
so a dead Redis costs one failed attempt per interval instead of a timeout per request, and the
cache resumes by itself once Redis is back.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Sequence
from typing import Protocol

from prometheus_client import Counter

from vpr.cluster.discovery import RateLimitedLog, connect_redis

log = logging.getLogger(__name__)


class Cache(Protocol):
    enabled: bool

    async def get_many(self, keys: Sequence[str]) -> list[bytes | None]: ...
    async def set_many(self, entries: dict[str, bytes]) -> None: ...
    async def close(self) -> None: ...


async def get_one(cache: Cache, key: str) -> bytes | None:
    return (await cache.get_many([key]))[0]


class NoCache:
    enabled = False

    async def get_many(self, keys: Sequence[str]) -> list[bytes | None]:
        return [None] * len(keys)

    async def set_many(self, entries: dict[str, bytes]) -> None:
        return None

    async def close(self) -> None:
        return None


class MemoryCache:
    """In-process LRU with a TTL, for a replica without Redis."""

    enabled = True

    def __init__(self, max_entries: int, ttl_s: float, clock=time.monotonic):
        self.max_entries = max_entries
        self.ttl_s = ttl_s
        self.clock = clock
        self._entries: OrderedDict[str, tuple[float, bytes]] = OrderedDict()

    async def get_many(self, keys: Sequence[str]) -> list[bytes | None]:
        found = []
        for key in keys:
            entry = self._entries.get(key)
            if entry is None or entry[0] <= self.clock():
                self._entries.pop(key, None)
                found.append(None)
                continue
            self._entries.move_to_end(key)
            found.append(entry[1])
        return found

    async def set_many(self, entries: dict[str, bytes]) -> None:
        expires = self.clock() + self.ttl_s
        for key, value in entries.items():
            self._entries[key] = (expires, value)
            self._entries.move_to_end(key)
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)

    async def close(self) -> None:
        self._entries.clear()


class RedisCache:
    """Entries under `prefix`, each expiring after `ttl_s`; one round trip for many keys (MGET, a pipeline)."""

    enabled = True

    def __init__(
        self,
        url: str,
        *,
        prefix: str,
        ttl_s: float,
        timeout_s: float,
        retry_s: float,
        name: str,
        errors: Counter,
        clock=time.monotonic,
    ):
        self.redis = connect_redis(url, timeout_s)
        self.prefix = prefix
        self.ttl_ms = max(1, int(ttl_s * 1000))
        self.retry_s = retry_s
        self.name = name  # in the warning: "router cache", "embedder cache"
        self.errors = errors
        self.clock = clock
        self._skip_until = float("-inf")
        self._warn = RateLimitedLog(log, clock=clock)

    def _available(self) -> bool:
        return self.clock() >= self._skip_until

    def _failed(self, operation: str, error: Exception) -> None:
        self.errors.inc()
        self._skip_until = self.clock() + self.retry_s
        self._warn.warning(
            "redis",
            "%s %s failed, going on uncached (next try in %.1fs): %s",
            self.name,
            operation,
            self.retry_s,
            error,
        )

    async def get_many(self, keys: Sequence[str]) -> list[bytes | None]:
        if not keys or not self._available():
            return [None] * len(keys)
        try:
            return await self.redis.mget([self.prefix + key for key in keys])
        except Exception as error:  # noqa: BLE001 - any Redis failure degrades to uncached
            self._failed("read", error)
            return [None] * len(keys)

    async def set_many(self, entries: dict[str, bytes]) -> None:
        if not entries or not self._available():
            return
        try:
            async with self.redis.pipeline(transaction=False) as pipe:
                for key, value in entries.items():
                    pipe.set(self.prefix + key, value, px=self.ttl_ms)
                await pipe.execute()
        except Exception as error:  # noqa: BLE001
            self._failed("write", error)

    async def close(self) -> None:
        await self.redis.aclose()


def make_cache(settings, *, name: str, errors: Counter) -> Cache:
    """Redis when `settings.cache_redis_url` is set, else an in-process LRU of `cache_memory_entries` (0: no cache).

    `settings` is any tier's settings with the `cache_*` fields (the embedder's and the router's share them).
    """
    if settings.cache_redis_url:
        return RedisCache(
            settings.cache_redis_url,
            prefix=settings.cache_prefix,
            ttl_s=settings.cache_ttl_s,
            timeout_s=settings.cache_timeout_s,
            retry_s=settings.cache_retry_s,
            name=name,
            errors=errors,
        )
    if settings.cache_memory_entries > 0:
        return MemoryCache(settings.cache_memory_entries, settings.cache_ttl_s)
    return NoCache()
