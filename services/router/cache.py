"""Caches of recent router answers: Redis (shared by router replicas) or an in-process LRU.

The key hashes everything in the request that decides an answer. The gallery versions are not in
the key: a router's own view of them lags a publish by up to its Info refresh, and a router
replica that has not refreshed yet would find the old version's answer under the old key. The
cached answer names the versions it came from instead, and it is served only while the shards
confirm those versions (services.router.servicer), so once every replica serves a new version,
as `gallery update` waits for, no router answers from the old one.
A cache never fails a search: a Redis error counts in vpr_router_cache_errors_total, is
logged (rate-limited), and Redis is skipped for `retry_s` before the next try, so a dead
Redis costs one failed attempt per interval instead of a timeout per query, and the cache
resumes by itself once Redis is back.
"""

from __future__ import annotations

import hashlib
import logging
import struct
import time
from collections import OrderedDict
from typing import Protocol

from prometheus_client import Counter

from vpr.cluster.discovery import RateLimitedLog, connect_redis
from vpr.v1 import router_pb2

log = logging.getLogger(__name__)

CACHE_HITS = Counter("vpr_router_cache_hits_total", "router answers served from the cache")
CACHE_MISSES = Counter("vpr_router_cache_misses_total", "router cache lookups that found nothing")
CACHE_ERRORS = Counter("vpr_router_cache_errors_total", "cache operations that failed (Redis down or slow)")


def cache_key(request: router_pb2.RouterSearchRequest) -> str:
    """sha256 of descriptors + model id + k + circle + cities + precision + voting + sequence (with its
    thumbnails) + re-ranking."""
    digest = hashlib.sha256()
    queries = request.queries
    digest.update(struct.pack("<II", queries.count, queries.dim))
    digest.update(queries.data)
    for text in (queries.model_id, ",".join(sorted(set(request.cities)))):
        digest.update(b"\x00" + text.encode())
    digest.update(struct.pack("<III", request.k, request.precision, request.vote_groups))
    if request.HasField("circle"):
        digest.update(struct.pack("<?ddd", True, request.circle.lat, request.circle.lng, request.circle.radius_m))
    if request.HasField("sequence"):
        sequence = request.sequence
        digest.update(b"\x00sequence" + struct.pack("<Iff", sequence.length, sequence.min_speed, sequence.max_speed))
        # Raw pixels change the answer: their mode, weight and the frames' thumbnails (vpr.pixels).
        digest.update(b"\x00pixels" + sequence.pixels.encode() + struct.pack("<f", sequence.pixel_weight))
        digest.update(hashlib.sha256(sequence.thumbnails).digest())
    if request.HasField("rerank"):
        digest.update(b"\x00rerank" + struct.pack("<I", request.rerank.k) + request.rerank.queries.settings_id.encode())
        for features in request.rerank.queries.features:
            digest.update(struct.pack("<I", len(features)) + features)
    return digest.hexdigest()


class QueryCache(Protocol):
    enabled: bool

    async def get(self, key: str) -> bytes | None: ...
    async def set(self, key: str, value: bytes) -> None: ...
    async def close(self) -> None: ...


class NoCache:
    enabled = False

    async def get(self, key: str) -> bytes | None:
        return None

    async def set(self, key: str, value: bytes) -> None:
        return None

    async def close(self) -> None:
        return None


class MemoryCache:
    """In-process LRU with a TTL, for a router without Redis."""

    enabled = True

    def __init__(self, max_entries: int, ttl_s: float, clock=time.monotonic):
        self.max_entries = max_entries
        self.ttl_s = ttl_s
        self.clock = clock
        self._entries: OrderedDict[str, tuple[float, bytes]] = OrderedDict()

    async def get(self, key: str) -> bytes | None:
        entry = self._entries.get(key)
        if entry is None or entry[0] <= self.clock():
            self._entries.pop(key, None)
            return None
        self._entries.move_to_end(key)
        return entry[1]

    async def set(self, key: str, value: bytes) -> None:
        self._entries[key] = (self.clock() + self.ttl_s, value)
        self._entries.move_to_end(key)
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)

    async def close(self) -> None:
        self._entries.clear()


class RedisCache:
    enabled = True

    def __init__(self, url: str, *, prefix: str, ttl_s: float, timeout_s: float, retry_s: float, clock=time.monotonic):
        self.redis = connect_redis(url, timeout_s)
        self.prefix = prefix
        self.ttl_ms = max(1, int(ttl_s * 1000))
        self.retry_s = retry_s
        self.clock = clock
        self._skip_until = float("-inf")
        self._warn = RateLimitedLog(log, clock=clock)

    def _available(self) -> bool:
        return self.clock() >= self._skip_until

    def _failed(self, operation: str, error: Exception) -> None:
        CACHE_ERRORS.inc()
        self._skip_until = self.clock() + self.retry_s
        self._warn.warning(
            "redis",
            "router cache %s failed, searching uncached (next try in %.1fs): %s",
            operation,
            self.retry_s,
            error,
        )

    async def get(self, key: str) -> bytes | None:
        if not self._available():
            return None
        try:
            return await self.redis.get(self.prefix + key)
        except Exception as error:  # noqa: BLE001 - any Redis failure degrades to uncached
            self._failed("read", error)
            return None

    async def set(self, key: str, value: bytes) -> None:
        if not self._available():
            return
        try:
            await self.redis.set(self.prefix + key, value, px=self.ttl_ms)
        except Exception as error:  # noqa: BLE001
            self._failed("write", error)

    async def close(self) -> None:
        await self.redis.aclose()


def make_cache(settings) -> QueryCache:
    if settings.cache_redis_url:
        return RedisCache(
            settings.cache_redis_url,
            prefix=settings.cache_prefix,
            ttl_s=settings.cache_ttl_s,
            timeout_s=settings.cache_timeout_s,
            retry_s=settings.cache_retry_s,
        )
    if settings.cache_memory_entries > 0:
        return MemoryCache(settings.cache_memory_entries, settings.cache_ttl_s)
    return NoCache()
