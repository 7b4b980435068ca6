"""Shard settings: env prefix VPR_SHARD_ (e.g. VPR_SHARD_STORE_ROOT, VPR_SHARD_CITY), plus the descriptor spec
under the names every tier shares (services.settings.DescriptorSettings)."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from services.settings import DescriptorSettings, ServiceSettings
from vpr.errors import InputError
from vpr.gallery.store import check_city


class ShardSettings(ServiceSettings, DescriptorSettings):
    section: ClassVar[str] = "shard"  # of the configuration file (services/settings.py)
    model_config = SettingsConfigDict(env_prefix="VPR_SHARD_")

    store_root: Path = Field(description="the gallery store's root folder (GalleryStore)")
    city: str = Field(description="the one city this shard serves")
    eager_load: bool = Field(True, description="load the index at start; False loads it on the first search")
    idle_unload_s: float = Field(0.0, ge=0, description="drop the index after this long without a search; 0 never")
    watch_interval_s: float = Field(5.0, ge=0, description="poll the store's CURRENT pointer this often; 0 disables")
    search_threads: int = Field(2, ge=1, le=64, description="threads running faiss searches")
    # Requests already run side by side on search_threads; OpenMP threads inside each search on top of them
    # (faiss's default: every core) oversubscribe the cores, the more so with several shards on one machine.
    faiss_threads: int = Field(1, ge=1, le=64, description="OpenMP threads inside one faiss search")
    # Re-ranking verifies candidates against their cached local features (<store>/<city>/local-features/);
    # the model only extracts the ones not cached yet, so it loads on the first re-ranked search.
    rerank_prepare: bool = Field(
        False,
        description="after each load, extract the version's missing local "
        "features in the background, so that the first re-ranked searches find them cached",
    )
    # The descriptor spec (VPR_MODEL, VPR_CHECKPOINT, VPR_INPUT_LONG_SIDE, VPR_LONG_SIDES, VPR_ENGINE, shared with
    # the embedders) must produce the gallery's model id, or the shard refuses to serve it; its model also
    # extracts the gallery local features not cached yet, and its scales pick the frozen re-ranking settings.
    verify_model: bool = Field(
        True,
        description="refuse a gallery whose model id the descriptor spec does not "
        "produce; turn off only for descriptors no vpr model made (imported or synthetic), "
        "which cannot be re-ranked",
    )
    # A city split into partitions (vpr.gallery.partitions) has a shard (with its replicas) per partition;
    # the router asks every partition and merges them, all at one version of the city. So a partition's
    # shard keeps its previous version after a swap until routers ask for the new one, which they do
    # once every partition holds it; it is dropped `previous_grace_s` after the first such request, or
    # `previous_max_s` after the swap.
    partition: int | None = Field(
        None, ge=0, description="the partition of a split city this shard serves; None: the whole city"
    )
    previous_grace_s: float = Field(
        30.0,
        ge=0,
        description="how long a partition's shard still serves its previous version after a swap, "
        "counted from the first search that asked for the new one",
    )
    # A shard nobody searches is never asked for the new version: it lets the previous one go after this long.
    previous_max_s: float = Field(
        300.0, ge=0, description="the longest a partition's shard keeps its previous version after a swap, asked or not"
    )
    # Registration in Redis so routers find this shard without a static file (vpr/cluster/discovery.py).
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
