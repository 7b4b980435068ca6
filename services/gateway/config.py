"""Gateway settings: environment variables prefixed VPR_GATEWAY_ (e.g. VPR_GATEWAY_DATABASE_URL).

Built once in __main__ (or by a test) with services.settings.load_settings and passed to `create_app`;
never read at import.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, ClassVar

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict
from sqlalchemy.engine import make_url

from services.gateway.auth import check_username
from services.gateway.forwarded import parse_networks
from services.settings import MutualTlsSettings
from vpr.images import DEFAULT_MAX_PIXELS
from vpr.search import MAX_K
from vpr.sequence import MAX_FRAMES

ENV_PREFIX = "VPR_GATEWAY_"
MIB = 1024 * 1024


class GatewaySettings(MutualTlsSettings):
    section: ClassVar[str] = "gateway"  # of the configuration file (services/settings.py)
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX)

    host: str = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)
    log_level: str = Field("INFO", pattern="^(DEBUG|INFO|WARNING|ERROR)$")
    # The reverse proxies in front of the gateway, whose X-Forwarded-For/-Proto are believed (forwarded.py).
    # A comma list in the environment: VPR_GATEWAY_TRUSTED_PROXIES=10.0.0.0/8,::1. Empty: the socket peer is
    # the client, whatever headers it sends.
    trusted_proxies: Annotated[tuple[str, ...], NoDecode] = Field(
        (), description="IP addresses and CIDR networks of trusted reverse proxies"
    )

    # Downstream tiers (comma lists balance over replicas, see vpr/cluster/clients.py).
    embedder_addr: str = Field("127.0.0.1:50051", description="embedder host:port[,host:port...]")
    router_addr: str = Field("127.0.0.1:50053", description="router host:port[,host:port...]")
    embedder_timeout_s: float = Field(30.0, gt=0)
    router_timeout_s: float = Field(5.0, gt=0)
    ready_timeout_s: float = Field(1.0, gt=0, description="deadline of each /readyz probe")
    # The shared gallery store, read for item images, POIs and counts (the router gives versions and boxes).
    store_root: Path = Field(Path("var/gallery"), description="the gallery store's root (GalleryStore)")

    # Persistence. SQLite by default; MySQL/MariaDB or PostgreSQL by URL.
    database_url: str = Field(
        "sqlite:///var/gateway/gateway.db",
        description="SQLAlchemy URL, e.g. mysql+pymysql://u:p@h/db, postgresql+psycopg://u@h/db",
    )
    migrate_on_start: bool = Field(True, description="run the Alembic migrations to head at start")
    storage_dir: Path = Field(Path("var/gateway"), description="saved predictions go under <storage_dir>/predictions/")
    prediction_retention_days: float = Field(30.0, gt=0, description="saved predictions older than this are deleted")
    retention_interval_s: float = Field(3600.0, gt=0, description="how often the retention sweep runs")

    # Users and authentication.
    session_idle_s: float = Field(300.0, gt=0, description="a web session ends after this long without activity")
    key_cache_s: float = Field(
        30.0, ge=0, description="while the database does not answer, keys it confirmed this recently still work"
    )
    session_cookie: str = Field("vpr_session", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    # The session cookie is Secure whenever the request came over HTTPS: TLS to the gateway itself, or
    # X-Forwarded-Proto: https from a trusted proxy. This forces it for every request (an HTTPS-only site
    # behind a proxy that sends no X-Forwarded-Proto).
    cookie_secure: bool = Field(False, description="always set the session cookie's Secure flag")
    # argon2id cost: the library's defaults (RFC 9106 low-memory profile); tests lower them to save CPU.
    argon2_time_cost: int = Field(3, ge=1)
    argon2_memory_kib: int = Field(65536, ge=8)
    argon2_parallelism: int = Field(4, ge=1)
    min_password_length: int = Field(10, ge=1)
    # The first admin, created on start when no admin exists yet. No default password exists anywhere.
    admin_username: str | None = None
    admin_password: SecretStr | None = None

    # Limits.
    max_files_per_request: int = Field(32, ge=1, le=1000)
    # A sequence's frames go in one request: a drive cut into requests restarts its lines at every cut.
    max_sequence_files: int = Field(
        MAX_FRAMES, ge=1, le=MAX_FRAMES, description="frames per request with sequence=true (max_request_bytes holds)"
    )
    max_file_bytes: int = Field(20 * MIB, ge=1)
    max_request_bytes: int = Field(100 * MIB, ge=1)
    max_pixels: int = Field(DEFAULT_MAX_PIXELS, ge=1, description="largest decoded upload (width × height)")
    max_k: int = Field(MAX_K, ge=1, le=MAX_K)
    default_k: int = Field(10, ge=1, le=MAX_K)
    max_saved_predictions: int = Field(20, ge=0, le=MAX_K)
    # Re-ranking (rerank=on) verifies the top max(k, this) global candidates per city (issue figures: K = 20).
    rerank_candidates: int = Field(20, ge=1, le=MAX_K)
    calibration_file: Path | None = Field(
        None,
        description="JSON of confidence calibrations keyed by model id (vpr/calibration.json's form), added to "
        "or replacing the packaged ones: for a model the package has no calibration for",
    )

    # Rate limits: fixed windows, in Redis when reachable (shared by replicas), else in process.
    redis_url: str | None = Field("redis://127.0.0.1:6379/0", description="None: in-process limits only")
    redis_prefix: str = Field("vpr:gateway:", description="key prefix of the rate-limit counters")
    redis_timeout_s: float = Field(0.2, gt=0)
    redis_retry_s: float = Field(5.0, ge=0, description="after a Redis error, count in process this long")
    login_rate_limit: int = Field(10, ge=1, description="login attempts per client address and username per window")
    login_rate_window_s: float = Field(60.0, gt=0)
    key_rate_limit: int = Field(600, ge=1, description="requests per API key (or web session user) per window")
    key_rate_window_s: float = Field(60.0, gt=0)

    # /metrics: with a token, only `Authorization: Bearer <token>` reads it; without one, only a direct
    # request from a loopback address (no X-Forwarded-For or Forwarded header) does (routes_health.py).
    metrics_token: SecretStr | None = Field(None, description="bearer token that Prometheus sends to /metrics")

    # Async jobs: a running job whose worker has not written progress this long is reported as lost.
    job_stale_s: float = Field(300.0, gt=0)
    history_limit: int = Field(50, ge=1, le=1000, description="searches shown per page of history")

    # The web interface (services/gateway/web.py). No tile URL: the map is drawn offline from the gallery's points.
    map_tile_url: str = Field("", description="e.g. https://tile.openstreetmap.org/{z}/{x}/{y}.png; empty: offline map")
    map_tile_attribution: str = Field("", description="shown under the map when map_tile_url is set")
    demo_data_dir: Path | None = Field(None, description="the demo data (<city>/queries.csv): true positions")

    @field_validator("trusted_proxies", mode="before")
    @classmethod
    def _proxy_list(cls, value):
        entries = value.split(",") if isinstance(value, str) else list(value)
        entries = [entry.strip() for entry in entries if entry.strip()]
        return tuple(str(network) for network in parse_networks(entries))

    @field_validator("admin_username")
    @classmethod
    def _admin_name(cls, value: str | None) -> str | None:
        return None if value is None else check_username(value)

    @field_validator("database_url")
    @classmethod
    def _known_database(cls, value: str) -> str:
        try:
            backend = make_url(value).get_backend_name()
        except Exception as error:  # noqa: BLE001 - sqlalchemy raises several types for a bad URL
            raise ValueError(f"not a database URL ({error})") from None
        if backend not in ("sqlite", "mysql", "mariadb", "postgresql"):
            raise ValueError(f"database {backend!r} is not supported; allowed: sqlite, mysql/mariadb, postgresql")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> GatewaySettings:
        if (self.admin_username is None) != (self.admin_password is None):
            raise ValueError("admin_username and admin_password come together (both or neither)")
        if self.admin_password is not None and len(self.admin_password.get_secret_value()) < self.min_password_length:
            raise ValueError(f"admin_password is shorter than min_password_length ({self.min_password_length})")
        if self.metrics_token is not None and len(self.metrics_token.get_secret_value()) < 16:
            raise ValueError("metrics_token is shorter than 16 characters")
        if self.max_file_bytes > self.max_request_bytes:
            raise ValueError(
                f"max_file_bytes ({self.max_file_bytes}) exceeds max_request_bytes "
                f"({self.max_request_bytes}): such a file could never be uploaded"
            )
        if self.default_k > self.max_k:
            raise ValueError(f"default_k ({self.default_k}) exceeds max_k ({self.max_k})")
        return self

    @property
    def predictions_dir(self) -> Path:
        return self.storage_dir / "predictions"
