"""Embedder settings: environment variables prefixed VPR_EMBEDDER_ (e.g. VPR_EMBEDDER_BACKEND=torch).

Built once in __main__ (or by a test) and passed down; never read at import. `load_settings` turns
pydantic's errors into one message per bad variable, named as the operator typed it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from services.runtime import LongSides, ServiceSettings
from vpr.images import DEFAULT_MAX_PIXELS
from vpr.models import DEFAULT_MODEL, MODEL_CONFIGS
from vpr.multiscale import DEFAULT_LONG_SIDES

ENV_PREFIX = "VPR_EMBEDDER_"
BACKENDS = ("onnxruntime", "torch")


class EmbedderSettings(ServiceSettings):
    # threads / max_batch / max_wait_ms defaults are measured (bench/bench_embedder.py; the figures are in
    # services/embedder/batcher.py): one intra-op thread per replica, scaled out by replicas, because a
    # second thread collapses whenever the core it needs is busy (torch fell to 1-3 img/s from 17 on the
    # shared 2-core box); at one thread batches of 4 cost nothing and pay 1.3-1.5x once threads are raised
    # on dedicated cores; waiting to fill a batch never paid: the forward pass in flight is the window.
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX)

    model_name: str = Field(DEFAULT_MODEL, description="a name from vpr.models.MODEL_CONFIGS")
    checkpoint: Path | None = Field(None, description="weights file (any layout vpr.models reads)")
    input_long_side: int | None = Field(None, ge=32, le=4096,
                                        description="override the model's input size (changes the model id)")
    # Multi-scale descriptors (vpr.multiscale): the mean of the model's descriptors at these long sides;
    # the model id then ends in "-ms320+512", so galleries of other scales refuse these queries.
    # Default 320,512 (vpr.multiscale.DEFAULT_LONG_SIDES, the frozen choice); empty: the model's input size.
    long_sides: LongSides = Field(DEFAULT_LONG_SIDES, description="comma-separated long sides whose descriptors are averaged, "
                                  "e.g. 320,512")
    backend: Literal["onnxruntime", "torch"] = "onnxruntime"
    threads: int = Field(1, ge=1, le=256, description="intra-op threads of the inference backend; "
                         "raise it only where the replica has that many cores to itself")
    decode_workers: int = Field(2, ge=1, le=64, description="threads decoding and resizing images")
    max_batch: int = Field(4, ge=1, le=256, description="images per forward pass, at most")
    max_wait_ms: float = Field(0.0, ge=0, le=1000, description="longest wait to fill a batch")
    # ~1 s of work at one thread: beyond that, pushing back (so the client tries another replica) beats queueing.
    max_queue: int = Field(64, ge=1, description="images admitted (decoding, queued or running) at once")
    onnx_cache_dir: Path = Field(Path("var/onnx-cache"), description="exported ONNX graphs, by model id")
    max_pixels: int = Field(DEFAULT_MAX_PIXELS, ge=1, description="largest decoded image (width × height)")
    probe_min_cosine: float = Field(0.999, gt=0, le=1,
                                    description="backend vs eager torch agreement required at start")
    max_images_per_request: int = Field(32, ge=1)

    @field_validator("model_name")
    @classmethod
    def _known_model(cls, value: str) -> str:
        if value not in MODEL_CONFIGS:
            raise ValueError(f"unknown model {value!r}; allowed: {', '.join(MODEL_CONFIGS)}")
        return value

    @field_validator("checkpoint")
    @classmethod
    def _checkpoint_is_a_file(cls, value: Path | None) -> Path | None:
        if value is not None and not value.is_file():
            raise ValueError(f"checkpoint file not found: {value}")
        return value

    @model_validator(mode="after")
    def _request_fits_queue(self) -> EmbedderSettings:
        if self.max_images_per_request > self.max_queue:
            raise ValueError(f"max_images_per_request ({self.max_images_per_request}) exceeds max_queue "
                             f"({self.max_queue}): such a request could never be admitted")
        return self


class SettingsError(ValueError):
    """Invalid configuration; the message names every bad environment variable."""


def load_settings(**values) -> EmbedderSettings:
    """Settings from the environment (keyword values win), or SettingsError naming the variables."""
    try:
        return EmbedderSettings(**values)
    except ValidationError as error:
        raise SettingsError(describe_validation_error(error)) from None


def describe_validation_error(error: ValidationError) -> str:
    lines = []
    for problem in error.errors():
        field = str(problem["loc"][0]) if problem["loc"] else ""
        where = f"{ENV_PREFIX}{field.upper()}" if field else f"{ENV_PREFIX}* settings"
        message = problem["msg"].removeprefix("Value error, ")
        given = f" (got {problem['input']!r})" if field and "input" in problem else ""
        lines.append(f"{where}: {message}{given}")
    return "invalid embedder settings:\n  " + "\n  ".join(lines)
