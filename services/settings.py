"""Settings of every tier: the fields they share, the descriptor spec the embedder and the shard share, and
the configuration file, and the one loader that reports bad settings the same way everywhere.

    settings = load_settings(ShardSettings)     # SettingsError naming each bad variable or file key

Each tier subclasses ServiceSettings with its own env prefix (VPR_SHARD_, ...). The descriptor's fields
(DescriptorSettings) are read under the same names in every tier, VPR_MODEL, VPR_CHECKPOINT,
VPR_INPUT_LONG_SIDE, VPR_LONG_SIDES and VPR_ENGINE, so an embedder and a shard started from one
environment describe one descriptor space. The per-tier names they had before still work, with a
deprecation warning; being one spec, an old name of either tier now sets it in both.

One TOML file (`--config PATH` or VPR_CONFIG) configures every tier and the CLI: a section per tier
([embedder], [shard], [router], [gateway], [cli]) plus the shared [descriptor]; its keys are the fields'
names. Keyword values win over the environment, which wins over the file. A tier checks the sections it
reads, and refuses an unknown section; services/config.py checks a whole file against every tier (`vpr
config show`). Secrets never go in the file: they come from the environment (Kubernetes Secrets); so do the
TLS files ([tls], refused in the file), which the clients of every process read there (vpr/cluster/tls.py).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tomllib
import warnings
from contextvars import ContextVar
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, TypeVar, get_args
from urllib.parse import urlsplit

from pydantic import (
    AliasChoices,
    BeforeValidator,
    Field,
    PrivateAttr,
    SecretStr,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, InitSettingsSource, NoDecode, PydanticBaseSettingsSource, SettingsConfigDict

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

CONFIG_ENV = "VPR_CONFIG"
# Every section a configuration file may hold (services/config.py maps each to the settings class reading it).
SECTIONS = ("descriptor", "tls", "embedder", "shard", "router", "gateway", "cli")
MASK = "********"


@dataclass(frozen=True)
class ConfigFile:
    """A configuration file as read: its sections, and what is wrong with it as a whole (unreadable, not TOML,
    an unknown section). Read once, so that what is checked is what is loaded."""

    path: Path
    sections: dict[str, dict[str, Any]] = field(default_factory=dict)
    problems: tuple[str, ...] = ()

    @classmethod
    def read(cls, path: str | Path) -> ConfigFile:
        path = Path(path)
        try:
            with path.open("rb") as file:
                data = tomllib.load(file)
        except OSError as error:
            return cls(path, problems=(f"{path}: cannot read the configuration file ({error.strerror})",))
        except tomllib.TOMLDecodeError as error:
            return cls(path, problems=(f"{path}: not valid TOML ({error})",))
        problems = [
            f"{path}: [{name}]: unknown section; known: {', '.join(SECTIONS)}"
            if isinstance(value, dict)
            else f"{path}: {name}: a key outside any section; keys go under [{'], ['.join(SECTIONS)}]"
            for name, value in data.items()
            if name not in SECTIONS or not isinstance(value, dict)
        ]
        sections = {name: value for name, value in data.items() if name in SECTIONS and isinstance(value, dict)}
        return cls(path, sections, tuple(problems))

    def where(self, section: str, key: str) -> str:
        return f"{self.path}: [{section}] {key}"

    def key_problems(self, settings_class: type[FileSettings], section: str) -> list[str]:
        """Keys of `section` that `settings_class` does not read there (a typo, or a key of another section),
        and secrets, which belong in the environment."""
        fields = section_fields(settings_class)[section]
        problems = []
        for key, value in self.sections.get(section, {}).items():
            if key not in fields:
                home = next((name for name, keys in section_fields(settings_class).items() if key in keys), None)
                problems.append(
                    f"{self.where(section, key)}: unknown key" + (f" (it goes in [{home}])" if home else "")
                )
            elif section == MutualTlsSettings.section:
                # A tier's clients (router -> shards, gateway -> embedders) and the CLI's open their channels from
                # these variables (vpr/cluster/tls.py), so a server set up from the file would face plaintext clients.
                problems.append(
                    f"{self.where(section, key)}: the TLS files come from the environment only: set "
                    f"{env_names(settings_class, key)[0]}, which every client of the process reads too"
                )
            elif is_secret(settings_class.model_fields[key], value):
                problems.append(
                    f"{self.where(section, key)}: a secret never goes in a file; set "
                    f"{env_names(settings_class, key)[0]} in the environment (e.g. from a Kubernetes Secret)"
                )
        return problems

    def source(self, settings_class: type[FileSettings], section: str) -> PydanticBaseSettingsSource:
        """The section's values as pydantic-settings reads keyword values (by field name), from the sections
        already read and checked: TomlConfigSettingsSource would read the file again, perhaps changed since."""
        return InitSettingsSource(settings_class, self.sections.get(section, {}))


def _url_password(value: Any) -> str | None:
    """The password a URL carries (a database's or Redis's: scheme://user:password@host/...), else None."""
    if not (isinstance(value, str) and "://" in value):
        return None
    try:
        return urlsplit(value).password
    except ValueError:  # not a URL after all (e.g. an unclosed IPv6 bracket); the field's validator says so
        return None


def is_secret(info: FieldInfo, value: Any) -> bool:
    """A credential: a SecretStr field, or a URL carrying a password."""
    return SecretStr in (info.annotation, *get_args(info.annotation)) or _url_password(value) is not None


def masked(value: Any) -> Any:
    """`value` as `vpr config show` prints it: a secret as MASK, a URL with its password as MASK."""
    if isinstance(value, SecretStr):
        return MASK
    if _url_password(value) is not None:
        parts = urlsplit(value)
        credentials, host = parts.netloc.rsplit("@", 1)
        return parts._replace(netloc=f"{credentials.split(':', 1)[0]}:{MASK}@{host}").geturl()
    return value


# The file a load_settings call is reading, for the sources of the class it builds (pydantic-settings builds
# the sources inside the class's constructor, with no argument of ours to carry it).
_LOADING: ContextVar[ConfigFile | None] = ContextVar("vpr_config_file", default=None)


class FileSettings(BaseSettings):
    """Settings that a configuration file holds too, under [section]; keyword values win over the environment,
    which wins over the file (services.settings.load_settings)."""

    section: ClassVar[str]

    @classmethod
    def settings_customise_sources(
        cls, settings_cls, init_settings, env_settings, dotenv_settings, file_secret_settings
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        config = _LOADING.get()
        files = () if config is None else tuple(config.source(settings_cls, s) for s in section_fields(settings_cls))
        return init_settings, env_settings, dotenv_settings, file_secret_settings, *files


class MutualTlsSettings(FileSettings):
    """Mutual TLS between the tiers (vpr.cluster.tls), under the same names in every tier and the gateway,
    whose clients read them too; checked at start, so a missing or unreadable file stops the process."""

    section: ClassVar[str] = "tls"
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


class CacheSettings(FileSettings):
    """A tier's cache of recent results (vpr.cluster.cache.make_cache), in the tier's own section and env
    prefix: Redis, shared by the replicas, when a URL is set, else an in-process LRU (0 entries: no cache).
    Each tier sets its own `cache_prefix` and `cache_memory_entries`."""

    cache_redis_url: str | None = None
    cache_prefix: str
    cache_ttl_s: float = Field(300.0, gt=0)
    cache_memory_entries: int = Field(ge=0)
    cache_timeout_s: float = Field(0.1, gt=0, description="a slower Redis counts as down for that request")
    cache_retry_s: float = Field(1.0, ge=0, description="after a Redis error, skip Redis this long, then retry")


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


class DescriptorSettings(FileSettings):
    """The descriptor a tier computes or serves (vpr.descriptor.DescriptorSpec), under the same names in
    every tier. Keyword arguments and the file's [descriptor] keys use the field names (model_name=...)."""

    section: ClassVar[str] = "descriptor"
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
    # The embedders extract the query's local features and the shards the gallery's in this format, so it
    # is shared like the model: a shard refuses query features of another format, naming both.
    local_features: Literal["full", "compact"] = Field(
        "full",
        validation_alias=_names("VPR_LOCAL_FEATURES"),
        description="re-ranking's gallery local features: full (about 119 KB a 512² crop) or compact "
        "(about 7.4 KB; vpr.rerank.COMPACT_SETTINGS, its R@1 cost in the README)",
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


def section_fields(settings_class: type[FileSettings]) -> dict[str, set[str]]:
    """The sections of a configuration file that `settings_class` reads, each with the fields it may set: the
    shared sections' fields in theirs alone, the rest in the class's own section."""
    shared = {
        base.section: set(base.model_fields)
        for base in (DescriptorSettings, MutualTlsSettings)
        if issubclass(settings_class, base)
    }
    own = set(settings_class.model_fields).difference(*shared.values())
    return shared if settings_class.section in shared else {**shared, settings_class.section: own}


class SettingsError(ValueError):
    """Invalid configuration; the message names every bad environment variable or file key."""


def load_settings(settings_class: type[SettingsT], config: str | Path | None = None, **values) -> SettingsT:
    """Settings from the configuration file (`config`, else $VPR_CONFIG, else none) under the environment, under
    keyword values; or SettingsError naming each bad variable as the operator typed it, or each bad key with its
    section and file. Deprecated environment names are reported once per load."""
    for old, new in DEPRECATED_NAMES.items():
        if old in os.environ and any(old in env_names(settings_class, name) for name in settings_class.model_fields):
            message = f"{old} is deprecated: set {new} instead"
            warnings.warn(message, DeprecationWarning, stacklevel=2)
            log.warning(message)
    path = config or os.environ.get(CONFIG_ENV)
    file = ConfigFile.read(path) if path else None
    if file is not None:
        problems = [
            *file.problems,
            *(p for s in section_fields(settings_class) for p in file.key_problems(settings_class, s)),
        ]
        if problems:
            raise SettingsError(_report(settings_class, problems))
    loading = _LOADING.set(file)
    try:
        return settings_class(**values)
    except ValidationError as error:
        raise SettingsError(describe(settings_class, error, file)) from None
    finally:
        _LOADING.reset(loading)


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    """`--config PATH` of a tier's `__main__`."""
    parser.add_argument(
        "--config",
        type=Path,
        metavar="PATH",
        help=f"configuration file (TOML; default ${CONFIG_ENV}); the environment overrides it",
    )


def settings_or_exit(settings_class: type[SettingsT], config: Path | None = None) -> SettingsT:
    """A tier's `__main__`: the settings, or the error naming each bad variable or key on stderr and exit 2."""
    try:
        return load_settings(settings_class, config)
    except SettingsError as error:
        print(error, file=sys.stderr)
        raise SystemExit(2) from None


def _aliases(info: FieldInfo) -> list[str]:
    if isinstance(info.validation_alias, AliasChoices):
        return [str(choice) for choice in info.validation_alias.choices]
    return [info.validation_alias] if isinstance(info.validation_alias, str) else []


def env_names(settings_class: type[BaseSettings], field: str) -> list[str]:
    """The environment names of a field, the one that wins first."""
    info = settings_class.model_fields.get(field)
    aliases = _aliases(info) if info is not None else []
    return aliases or [f"{settings_class.model_config.get('env_prefix', '')}{field}".upper()]


def _field_of(settings_class: type[BaseSettings], loc: str) -> str:
    """The field a validation error is about (pydantic reports an aliased field by the alias it read)."""
    return next((name for name, info in settings_class.model_fields.items() if loc in _aliases(info)), loc)


def _report(settings_class: type[BaseSettings], lines: list[str]) -> str:
    tier = settings_class.model_config.get("env_prefix", "").removeprefix("VPR_").rstrip("_").lower() or "vpr"
    return f"invalid {tier} settings:\n  " + "\n  ".join(lines)


def describe(settings_class: type[FileSettings], error: ValidationError, file: ConfigFile | None = None) -> str:
    """One line per problem, naming where the bad value came from: the environment variable that set it, else
    the file's key, else the variable that would set it."""
    prefix = settings_class.model_config.get("env_prefix", "")
    in_file = {
        key: section
        for section in section_fields(settings_class)
        for key in (file.sections.get(section, {}) if file else {})
    }
    lines = []
    for problem in error.errors():
        field = _field_of(settings_class, str(problem["loc"][0])) if problem["loc"] else ""
        if field:
            names = env_names(settings_class, field)
            where = next((name for name in names if name in os.environ), None)
            if where is None:
                where = file.where(in_file[field], field) if field in in_file else names[0]
        else:
            where = f"{prefix}* settings"
        info = settings_class.model_fields.get(field)
        secret = info is not None and is_secret(info, problem.get("input"))
        shown = info is not None and "input" in problem and not secret and problem["type"] != "missing"
        given = f" (got {problem['input']!r})" if shown else ""
        lines.append(f"{where}: {problem['msg'].removeprefix('Value error, ')}{given}")
    return _report(settings_class, lines)
