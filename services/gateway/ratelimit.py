"""Fixed-window rate limits, in Redis when it answers (shared by every gateway replica), else in process.

A window is `floor(now / window_s)` of the app's clock, so a test moves time instead of sleeping, and
every replica agrees on the window without coordination. When Redis fails, counting falls back to
this process for `retry_s` (a replica then allows up to N per window on its own: degraded, not open).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from datetime import UTC

import redis

from services.gateway.errors import ApiError

log = logging.getLogger(__name__)


class RateLimiter:
    def __init__(self, clock, redis_url: str | None, prefix: str, timeout_s: float = 0.2, retry_s: float = 5.0):
        self.clock = clock
        self.prefix = prefix
        self.retry_s = retry_s
        self.redis = (
            redis.Redis.from_url(redis_url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s)
            if redis_url
            else None
        )
        self._redis_down_until = 0.0  # time.monotonic(): a real pause, whatever the app's clock says
        self._counts: dict[str, tuple[int, float]] = {}  # key -> (count, end of its window)
        self._lock = threading.Lock()

    @property
    def backend(self) -> str:
        return "redis" if self.redis is not None and time.monotonic() >= self._redis_down_until else "memory"

    def _now(self) -> float:
        return self.clock().replace(tzinfo=UTC).timestamp()

    def hit(self, scope: str, identity: str, limit: int, window_s: float) -> None:
        """Count one event of `identity` in `scope`; ApiError 429 with Retry-After past `limit` per window."""
        now = self._now()
        window = math.floor(now / window_s)
        key = f"{self.prefix}rl:{scope}:{identity}:{window}"
        count = self._count_redis(key, window_s) if self.backend == "redis" else None
        if count is None:
            count = self._count_memory(key, now, (window + 1) * window_s)
        if count > limit:
            retry_after = max(1, math.ceil((window + 1) * window_s - now))
            raise ApiError(
                429,
                f"too many {scope} for this {'login' if scope == 'logins' else 'caller'}: "
                f"at most {limit} per {window_s:g} s; retry in {retry_after} s",
                headers={"Retry-After": str(retry_after)},
            )

    def _count_redis(self, key: str, window_s: float) -> int | None:
        try:
            pipeline = self.redis.pipeline()
            pipeline.incr(key)
            pipeline.expire(key, math.ceil(window_s) + 1)
            count, _ = pipeline.execute()
            return int(count)
        except (redis.RedisError, OSError) as error:
            self._redis_down_until = time.monotonic() + self.retry_s
            log.warning("rate limits counted in process for %.0f s: Redis failed (%s)", self.retry_s, error)
            return None

    def _count_memory(self, key: str, now: float, window_end: float) -> int:
        with self._lock:
            if len(self._counts) > 10_000:  # forget finished windows rather than grow without bound
                self._counts = {k: v for k, v in self._counts.items() if v[1] > now}
            count = self._counts.get(key, (0, window_end))[0] + 1
            self._counts[key] = (count, window_end)
            return count

    def close(self) -> None:
        if self.redis is not None:
            self.redis.close()
