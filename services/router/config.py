"""Router settings: env prefix VPR_ROUTER_ (e.g. VPR_ROUTER_SHARDS_FILE, VPR_ROUTER_CACHE_REDIS_URL)."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic import Field, model_validator
from pydantic_settings import SettingsConfigDict

from services.settings import CacheSettings, ServiceSettings


class RouterSettings(ServiceSettings, CacheSettings):
    section: ClassVar[str] = "router"  # of the configuration file (services/settings.py)
    model_config = SettingsConfigDict(env_prefix="VPR_ROUTER_")

    # Where shards come from: a static file, Redis registrations (vpr/cluster/discovery.py), or both.
    shards_file: Path | None = Field(None, description='JSON: {"shards": [{"city": "turin", "addresses": ["h:p"]}]}')
    registry_redis_url: str | None = Field(None, description="read shard registrations from this Redis")
    registry_prefix: str = "vpr:shard:"
    registry_refresh_s: float = Field(2.0, gt=0, description="re-read the registry this often")
    info_refresh_s: float = Field(2.0, gt=0, description="ask every shard for its Info this often")
    # Deadlines: the whole request, and each shard call inside it.
    request_deadline_s: float = Field(2.0, gt=0, description="upper bound; a shorter client deadline wins")
    shard_deadline_s: float = Field(1.0, gt=0)
    reconnect_backoff_max_s: float = Field(1.0, gt=0, description="longest wait before redialling a dead shard")
    # Cache of recent answers (services.router.cache).
    cache_prefix: str = "vpr:router:cache:v1:"
    cache_memory_entries: int = Field(10_000, ge=0)
    # Hedging: a replica slower than the city's recent p95 gets a second request to another replica.
    hedge_enabled: bool = True
    hedge_window: int = Field(64, ge=4, description="recent latencies kept per city")
    hedge_min_samples: int = Field(16, ge=1, description="no hedging before this many latencies are known")
    hedge_percentile: float = Field(95.0, gt=0, le=100)
    hedge_min_delay_s: float = Field(0.005, ge=0, description="never hedge sooner than this")

    @model_validator(mode="after")
    def _hedge_window_holds_min_samples(self):
        if self.hedge_min_samples > self.hedge_window:
            raise ValueError(f"hedge_min_samples ({self.hedge_min_samples}) exceeds hedge_window ({self.hedge_window})")
        return self
