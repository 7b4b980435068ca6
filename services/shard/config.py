"""Shard settings: env prefix VPR_SHARD_ (e.g. VPR_SHARD_STORE_ROOT, VPR_SHARD_CITY)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from services.runtime import LongSides, ServiceSettings
from vpr.errors import InputError
from vpr.gallery.store import check_city
from vpr.models import DEFAULT_MODEL
from vpr.multiscale import DEFAULT_LONG_SIDES


class ShardSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="VPR_SHARD_")

    store_root: Path = Field(description="the gallery store's root folder (GalleryStore)")
    city: str = Field(description="the one city this shard serves")
    eager_load: bool = Field(True, description="load the index at start; False loads it on the first search")
    idle_unload_s: float = Field(0.0, ge=0, description="drop the index after this long without a search; 0 never")
    watch_interval_s: float = Field(5.0, ge=0, description="poll the store's CURRENT pointer this often; 0 disables")
    search_threads: int = Field(2, ge=1, le=64, description="threads running faiss searches")
    # Re-ranking verifies candidates against their cached local features (<store>/<city>/local-features/);
    # the model only extracts the ones not cached yet, so it loads on the first re-ranked search.
    rerank_prepare: bool = Field(False, description="after each load, extract the version's missing local "
                                 "features in the background, so that the first re-ranked searches find them cached")
    # Set them as the embedders' VPR_EMBEDDER_MODEL_NAME / _CHECKPOINT / _INPUT_LONG_SIDE: the model ids must agree.
    model_name: str = Field(DEFAULT_MODEL, description="the gallery's model (a vpr.models.MODEL_CONFIGS name)")
    checkpoint: Path | None = Field(None, description="its weights file, when not the built-in default")
    input_long_side: int | None = Field(None, ge=32, le=4096, description="its input size override, if any")
    # Gallery local features not cached yet are extracted by whole passes in ONNX Runtime (the export, with
    # block 10's map as a second output, cached under <store>/.onnx-cache): 3.5× eager torch's partial pass.
    engine: Literal["onnxruntime", "torch"] = "onnxruntime"
    long_sides: LongSides = Field(DEFAULT_LONG_SIDES, description="the gallery's multi-scale long sides (as "
                                  "VPR_EMBEDDER_LONG_SIDES; empty: the model's input size): they pick the frozen "
                                  "re-ranking settings")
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
