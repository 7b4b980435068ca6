"""What a running gateway holds (`Gateway`) and the one place that finds it on the app (`gateway_of`).

`create_app` builds the Gateway and hangs it on `app.state`. Handlers receive it as a dependency
(`deps.GatewayDep`); code that FastAPI does not inject into (middleware, exception handlers, a test holding the app)
calls `gateway_of`, so the untyped `app.state` is read nowhere else.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import sqlalchemy as sa
from fastapi import FastAPI
from starlette.requests import HTTPConnection

from services.gateway.auth import Authenticator
from services.gateway.catalog import GalleryCatalog
from services.gateway.config import GatewaySettings
from services.gateway.db import Database
from services.gateway.jobs import JobRunner
from services.gateway.models import User
from services.gateway.ratelimit import RateLimiter
from services.gateway.searching import SearchEngine
from services.gateway.storage import PredictionStore

log = logging.getLogger(__name__)

Clock = Callable[[], datetime]


def utc_now() -> datetime:
    """Naive UTC (what every column stores)."""
    return datetime.now(UTC).replace(tzinfo=None)


@dataclass
class Gateway:
    """Settings, the injectable clock, the database, authentication, rate limits, the prediction store, the
    gallery catalog and, once the app has started in its event loop, the gRPC clients (engine) and jobs."""

    settings: GatewaySettings
    clock: Clock
    database: Database
    auth: Authenticator
    limiter: RateLimiter
    storage: PredictionStore
    catalog: GalleryCatalog
    engine: SearchEngine | None = None
    jobs: JobRunner | None = None
    _tasks: list[asyncio.Task] = field(default_factory=list)

    def ensure_first_admin(self) -> None:
        """VPR_GATEWAY_ADMIN_USERNAME/_PASSWORD create the first admin, once: only while no admin exists."""
        settings = self.settings
        if settings.admin_username is None:
            return
        with self.database.session() as db:
            if db.scalar(sa.select(User.id).where(User.role == "admin").limit(1)) is not None:
                return
            self.auth.create_user(db, settings.admin_username, settings.admin_password.get_secret_value(), "admin")
        log.info("created the first admin %r from the environment", settings.admin_username)

    def sweep(self) -> dict:
        """Retention of saved predictions and removal of idle sessions; returns what went."""
        removed = self.storage.purge(timedelta(days=self.settings.prediction_retention_days))
        sessions = self.auth.purge_sessions()
        return {"predictions_removed": removed, "sessions_removed": sessions}


def gateway_of(app_or_connection: FastAPI | HTTPConnection) -> Gateway:
    """The app's Gateway, from the app or from a request (an HTTPConnection knows its app)."""
    app = app_or_connection.app if isinstance(app_or_connection, HTTPConnection) else app_or_connection
    return app.state.gateway


__all__ = ["Clock", "Gateway", "gateway_of", "utc_now"]
