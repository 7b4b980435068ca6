"""Embedder settings: environment variables prefixed VPR_EMBEDDER_ (e.g. VPR_EMBEDDER_THREADS), plus the
descriptor spec under the names every tier shares (VPR_MODEL, VPR_ENGINE, ..., services.settings).

Built once in __main__ (or by a test) with services.settings.load_settings and passed down; never read
at import.
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic import Field, model_validator
from pydantic_settings import SettingsConfigDict

from services.settings import CacheSettings, DescriptorSettings, ServiceSettings
from vpr.images import DEFAULT_MAX_PIXELS

ENV_PREFIX = "VPR_EMBEDDER_"


class EmbedderSettings(ServiceSettings, DescriptorSettings, CacheSettings):
    # threads / max_batch / max_wait_ms defaults: services/embedder/batcher.py says why, and
    # bench/bench_embedder.py --service-sweep measures them.
    section: ClassVar[str] = "embedder"  # of the configuration file (services/settings.py)
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX)

    threads: int = Field(
        1,
        ge=1,
        le=256,
        description="intra-op threads of the inference backend; "
        "raise it only where the replica has that many cores to itself",
    )
    decode_workers: int = Field(2, ge=1, le=64, description="threads decoding and resizing images")
    max_batch: int = Field(4, ge=1, le=256, description="images per forward pass, at most")
    max_wait_ms: float = Field(0.0, ge=0, le=1000, description="longest wait to fill a batch")
    # ~1 s of work at one thread: beyond that, pushing back (so the client tries another replica) beats queueing.
    max_queue: int = Field(64, ge=1, description="images admitted (decoding, queued or running) at once")
    onnx_cache_dir: Path = Field(Path("var/onnx-cache"), description="exported ONNX graphs, by model id")
    max_pixels: int = Field(DEFAULT_MAX_PIXELS, ge=1, description="largest decoded image (width × height)")
    probe_min_cosine: float = Field(0.999, gt=0, le=1, description="backend vs eager torch agreement required at start")
    max_images_per_request: int = Field(32, ge=1)
    # Recent descriptors by image (services.embedder.cache); an entry is a descriptor, 3-5 KB.
    cache_prefix: str = "vpr:embedder:cache:v1:"
    cache_memory_entries: int = Field(1000, ge=0)

    @model_validator(mode="after")
    def _request_fits_queue(self) -> EmbedderSettings:
        if self.max_images_per_request > self.max_queue:
            raise ValueError(
                f"max_images_per_request ({self.max_images_per_request}) exceeds max_queue "
                f"({self.max_queue}): such a request could never be admitted"
            )
        return self
