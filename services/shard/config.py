"""Shard settings: env prefix VPR_SHARD_ (e.g. VPR_SHARD_STORE_ROOT, VPR_SHARD_CITY)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from services.runtime import ServiceSettings
from vpr.errors import InputError
from vpr.gallery.store import check_city


class ShardSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="VPR_SHARD_")

    store_root: Path = Field(description="the gallery store's root folder (GalleryStore)")
    city: str = Field(description="the one city this shard serves")
    eager_load: bool = Field(True, description="load the index at start; False loads it on the first search")
    idle_unload_s: float = Field(0.0, ge=0, description="drop the index after this long without a search; 0 never")
    watch_interval_s: float = Field(5.0, ge=0, description="poll the store's CURRENT pointer this often; 0 disables")
    search_threads: int = Field(2, ge=1, le=64, description="threads running faiss searches")
    # Registration in Redis so routers find this shard without a static file (services/discovery.py).
    registry_redis_url: str | None = Field(None, description="e.g. redis://127.0.0.1:6379/0; None: no registration")
    registry_prefix: str = "vpr:shard:"
    registry_ttl_s: float = Field(10.0, gt=0, description="a registration expires unless refreshed within this")
    advertise_address: str | None = Field(None, description="host:port routers should dial; default host:<bound port>")

    @field_validator("city")
    @classmethod
    def _valid_city(cls, value: str) -> str:
        try:
            return check_city(value)
        except InputError as error:
            raise ValueError(error.message) from None
