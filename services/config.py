"""The configuration file as a whole: the settings class of every section (services.settings.SECTIONS), the
check of a whole file, and the effective configuration that `vpr config show` prints.

A tier reads and checks only its own sections (no tier imports another, so none knows the others' keys);
this module knows them all, so the CLI, which reads a file through it, catches a typo in any section.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, create_model
from pydantic_settings import SettingsConfigDict

from services.embedder.config import EmbedderSettings
from services.gateway.config import GatewaySettings
from services.router.config import RouterSettings
from services.settings import (
    CONFIG_ENV,
    ConfigFile,
    DescriptorSettings,
    FileSettings,
    MutualTlsSettings,
    SettingsError,
    env_names,
    load_settings,
    masked,
    section_fields,
)
from services.shard.config import ShardSettings


class CliSettings(FileSettings):
    """The CLI's own options (vpr/cli.py), under the environment names those options read; its descriptor is
    the shared [descriptor]."""

    section: ClassVar[str] = "cli"
    model_config = SettingsConfigDict(populate_by_name=True)

    store: Path = Field(Path("var/gallery"), validation_alias="VPR_STORE", description="the gallery store")
    embedder: str | None = Field(None, validation_alias="VPR_EMBEDDER_ADDR", description="embedder host:port[,...]")
    router: str | None = Field(None, validation_alias="VPR_ROUTER_ADDR", description="router host:port")


SETTINGS: dict[str, type[FileSettings]] = {
    "descriptor": DescriptorSettings,
    "tls": MutualTlsSettings,
    "embedder": EmbedderSettings,
    "shard": ShardSettings,
    "router": RouterSettings,
    "gateway": GatewaySettings,
    "cli": CliSettings,
}


def check_file(path: str | Path) -> ConfigFile:
    """The file, read, or SettingsError naming each unknown section, unknown key and secret in any section."""
    file = ConfigFile.read(path)
    problems = [*file.problems, *(p for s in file.sections for p in file.key_problems(SETTINGS[s], s))]
    if problems:
        raise SettingsError(f"invalid configuration file {path}:\n  " + "\n  ".join(problems))
    return file


def _shown(settings_class: type[FileSettings]) -> type[FileSettings]:
    """`settings_class` with its required fields optional: a field that each process sets for itself (a shard's
    city) is shown as unset rather than failing the whole configuration."""
    required = {
        name: (info.annotation | None, Field(None, validate_default=False))
        for name, info in settings_class.model_fields.items()
        if info.is_required()
    }
    if not required:
        return settings_class
    return create_model(settings_class.__name__, __base__=settings_class, **required)


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml(item) for item in value) + "]"
    return json.dumps(str(value), ensure_ascii=False)  # a TOML basic string: JSON's escapes are TOML's


def effective_toml(config: str | Path | None = None) -> str:
    """Every section after the file (`config`, else $VPR_CONFIG) and the environment, as TOML, secrets masked;
    SettingsError as a tier would raise it at start."""
    path = config or os.environ.get(CONFIG_ENV)
    if path:
        check_file(path)
    lines = [f"# the effective configuration: {f'{path} under ' if path else ''}the environment"]
    for section, settings_class in SETTINGS.items():
        settings = load_settings(_shown(settings_class), config=path)
        lines += ["", f"[{section}]"]
        for key in (name for name in settings_class.model_fields if name in section_fields(settings_class)[section]):
            value = masked(getattr(settings, key))
            if value is None:
                required = settings_class.model_fields[key].is_required()
                note = f"required: set {env_names(settings_class, key)[0]}" if required else "unset"
                lines.append(f"# {key}: {note}")
            else:
                lines.append(f"{key} = {_toml(value)}")
    return "\n".join(lines) + "\n"
