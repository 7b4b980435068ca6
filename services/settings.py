"""Settings of every tier: the fields they share, the descriptor spec the embedder and the shard share, and
the one loader that reports bad settings the same way everywhere.

    settings = load_settings(ShardSettings)     # SettingsError naming each bad environment variable

Each tier subclasses ServiceSettings with its own env prefix (VPR_SHARD_, ...). The descriptor's fields
(DescriptorSettings) are read under the same names in every tier, VPR_MODEL, VPR_CHECKPOINT,
VPR_INPUT_LONG_SIDE, VPR_LONG_SIDES and VPR_ENGINE, so an embedder and a shard started from one
environment describe one descriptor space. The per-tier names they had before still work, with a
deprecation warning; being one spec, an old name of either tier now sets it in both.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings
from pathlib import Path
from typing import Annotated, Literal, TypeVar

from pydantic import (
    AliasChoices,
    BeforeValidator,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from vpr.cluster.tls import MutualTls
from vpr.descriptor import ENGINES, DescriptorSpec
from vpr.errors import InputError
from vpr.models import DEFAULT_MODEL, MODEL_CONFIGS
from vpr.multiscale import DEFAULT_LONG_SIDES, parse_long_sides

log = logging.getLogger(__name__)

SettingsT = TypeVar("SettingsT", bound=BaseSettings)


def _long_sides(value) -> tuple[int, ...]:
    try:
        return parse_long_sides(value)
    except InputError as error:
        raise ValueError(error.message) from None


# "320,512" in the environment (not JSON): the long sides of a multi-scale descriptor (vpr.multiscale).
LongSides = Annotated[tuple[int, ...], NoDecode, BeforeValidator(_long_sides)]


class MutualTlsSettings(BaseSettings):
    """Mutual TLS between the tiers (vpr.cluster.tls), under the same names in every tier and the gateway,
    whose clients read them too; checked at start, so a missing or unreadable file stops the process."""

    model_config = SettingsConfigDict(populate_by_name=True)

    tls_ca_file: Path | None = Field(None, validation_alias="VPR_TLS_CA_FILE", description="CA of every tier's cert")
    tls_cert_file: Path | None = Field(None, validation_alias="VPR_TLS_CERT_FILE", description="this process's cert")
    tls_key_file: Path | None = Field(None, validation_alias="VPR_TLS_KEY_FILE", description="this process's key")
    _tls: MutualTls | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _tls_files_read(self):
        try:
            self._tls = MutualTls.from_files(self.tls_ca_file, self.tls_cert_file, self.tls_key_file)
        except InputError as error:
            raise ValueError(f"{error.field}: {error.message}") from None
        return self

    @property
    def tls(self) -> MutualTls | None:
        return self._tls


class ServiceSettings(MutualTlsSettings):
    """Fields every gRPC tier has; each tier subclasses with its own env prefix (VPR_SHARD_, ...)."""

    host: str = "127.0.0.1"
    port: int = Field(0, ge=0, le=65535, description="gRPC port; 0 picks a free one")
    metrics_port: int | None = Field(None, ge=0, le=65535, description="Prometheus /metrics; None disables")
    # Under mutual TLS a kubelet's gRPC probe holds no client certificate, so the probes need a port of
    # their own: plaintext, serving grpc.health.v1 and nothing else.
    health_port: int | None = Field(
        None, ge=0, le=65535, description="plaintext port serving only grpc.health.v1 (probes); None disables"
    )
    log_level: str = Field("INFO", pattern="^(DEBUG|INFO|WARNING|ERROR)$")
    # gRPC's default is 4 MB; batches of panoramas or descriptors can be larger, so set it on purpose.
    max_message_bytes: int = Field(64 * 1024 * 1024, ge=1024)
    grace_s: float = Field(5.0, ge=0, description="drain time for in-flight rpcs on SIGTERM")


def _names(new: str, *old: str) -> AliasChoices:
    """Environment names of a shared field: the new one first (it wins when several are set)."""
    return AliasChoices(new, *old)


# Old names of the descriptor's fields -> the name that replaces them.
DEPRECATED_NAMES = {
    "VPR_EMBEDDER_MODEL_NAME": "VPR_MODEL",
    "VPR_SHARD_MODEL_NAME": "VPR_MODEL",
    "VPR_EMBEDDER_CHECKPOINT": "VPR_CHECKPOINT",
    "VPR_SHARD_CHECKPOINT": "VPR_CHECKPOINT",
    "VPR_EMBEDDER_INPUT_LONG_SIDE": "VPR_INPUT_LONG_SIDE",
    "VPR_SHARD_INPUT_LONG_SIDE": "VPR_INPUT_LONG_SIDE",
    "VPR_EMBEDDER_LONG_SIDES": "VPR_LONG_SIDES",
    "VPR_SHARD_LONG_SIDES": "VPR_LONG_SIDES",
    "VPR_EMBEDDER_BACKEND": "VPR_ENGINE",
    "VPR_SHARD_ENGINE": "VPR_ENGINE",
}


def _old(new: str) -> list[str]:
    return [old for old, replacement in DEPRECATED_NAMES.items() if replacement == new]


class DescriptorSettings(BaseSettings):
    """The descriptor a tier computes or serves (vpr.descriptor.DescriptorSpec), under the same names in
    every tier. Keyword arguments use the field names (model_name=..., engine=...)."""

    model_config = SettingsConfigDict(populate_by_name=True)

    model_name: str = Field(
        DEFAULT_MODEL,
        validation_alias=_names("VPR_MODEL", *_old("VPR_MODEL")),
        description="a name from vpr.models.MODEL_CONFIGS",
    )
    checkpoint: Path | None = Field(
        None,
        validation_alias=_names("VPR_CHECKPOINT", *_old("VPR_CHECKPOINT")),
        description="weights file (any layout vpr.models reads)",
    )
    input_long_side: int | None = Field(
        None,
        ge=32,
        le=4096,
        validation_alias=_names("VPR_INPUT_LONG_SIDE", *_old("VPR_INPUT_LONG_SIDE")),
        description="override the model's input size (changes the model id)",
    )
    # Multi-scale descriptors (vpr.multiscale): the mean of the model's descriptors at these long sides; the
    # model id then ends in "-ms320+512", so galleries of other scales refuse these queries. Empty: the
    # model's input size alone.
    long_sides: LongSides = Field(
        DEFAULT_LONG_SIDES,
        validation_alias=_names("VPR_LONG_SIDES", *_old("VPR_LONG_SIDES")),
        description="comma-separated long sides whose descriptors are averaged, e.g. 320,512",
    )
    engine: Literal["onnxruntime", "torch"] = Field(
        "onnxruntime",
        validation_alias=_names("VPR_ENGINE", *_old("VPR_ENGINE")),
        description=f"what runs the forward passes: {', '.join(ENGINES)}",
    )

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

    @property
    def descriptor(self) -> DescriptorSpec:
        return DescriptorSpec(
            model_name=self.model_name,
            checkpoint=self.checkpoint,
            input_long_side=self.input_long_side,
            long_sides=self.long_sides,
            engine=self.engine,
        )


class SettingsError(ValueError):
    """Invalid configuration; the message names every bad environment variable."""


def load_settings(settings_class: type[SettingsT], **values) -> SettingsT:
    """Settings from the environment (keyword values win), or SettingsError naming each bad variable as the
    operator typed it. Deprecated environment names are reported once per load."""
    for old, new in DEPRECATED_NAMES.items():
        if old in os.environ and any(old in _env_names(settings_class, name) for name in settings_class.model_fields):
            message = f"{old} is deprecated: set {new} instead"
            warnings.warn(message, DeprecationWarning, stacklevel=2)
            log.warning(message)
    try:
        return settings_class(**values)
    except ValidationError as error:
        raise SettingsError(describe(settings_class, error)) from None


def settings_or_exit(settings_class: type[SettingsT]) -> SettingsT:
    """A tier's `__main__`: the settings, or the error naming each bad variable on stderr and exit status 2."""
    try:
        return load_settings(settings_class)
    except SettingsError as error:
        print(error, file=sys.stderr)
        raise SystemExit(2) from None


def _env_names(settings_class: type[BaseSettings], field: str) -> list[str]:
    info = settings_class.model_fields.get(field)
    if info is not None and isinstance(info.validation_alias, AliasChoices):
        return [str(choice) for choice in info.validation_alias.choices]
    return [f"{settings_class.model_config.get('env_prefix', '')}{field}".upper()]


def _field_of(settings_class: type[BaseSettings], loc: str) -> str:
    """The field a validation error is about (pydantic reports an aliased field by the alias it read)."""
    for name, info in settings_class.model_fields.items():
        if isinstance(info.validation_alias, AliasChoices) and loc in map(str, info.validation_alias.choices):
            return name
    return loc


def describe(settings_class: type[BaseSettings], error: ValidationError) -> str:
    prefix = settings_class.model_config.get("env_prefix", "")
    lines = []
    for problem in error.errors():
        field = _field_of(settings_class, str(problem["loc"][0])) if problem["loc"] else ""
        if field:
            names = _env_names(settings_class, field)
            where = next((name for name in names if name in os.environ), names[0])
        else:
            where = f"{prefix}* settings"
        secret = "password" in field or "secret" in field or "token" in field
        shown = field and "input" in problem and not secret and problem["type"] != "missing"
        given = f" (got {problem['input']!r})" if shown else ""
        lines.append(f"{where}: {problem['msg'].removeprefix('Value error, ')}{given}")
    tier = prefix.removeprefix("VPR_").rstrip("_").lower() or "vpr"
    return f"invalid {tier} settings:\n  " + "\n  ".join(lines)
