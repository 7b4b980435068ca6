"""Per-city latency windows that say when a shard call is late enough to hedge.

A call still running after the city's recent p95 (never sooner than `min_delay_s`) is late:
the router sends the same request to another replica and takes whichever answers first.
Only the winning attempt's own latency enters the window, so a slow replica does not drag
the p95 up to its own speed and silence the hedges it should trigger.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class LatencyTracker:
    def __init__(
        self,
        window: int = 64,
        min_samples: int = 16,
        percentile: float = 95.0,
        min_delay_s: float = 0.005,
        enabled: bool = True,
    ):
        self.window = window
        self.min_samples = min_samples
        self.percentile = percentile
        self.min_delay_s = min_delay_s
        self.enabled = enabled
        self._latencies: dict[str, deque[float]] = {}

    def record(self, city: str, seconds: float) -> None:
        self._latencies.setdefault(city, deque(maxlen=self.window)).append(seconds)

    def hedge_delay(self, city: str) -> float | None:
        """Seconds after which a call to `city` is hedged; None: not (yet) — too few samples or disabled."""
        samples = self._latencies.get(city)
        if not self.enabled or samples is None or len(samples) < self.min_samples:
            return None
        return max(self.min_delay_s, float(np.percentile(np.fromiter(samples, float), self.percentile)))
