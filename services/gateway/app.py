"""The gateway application: `create_app(settings, clock=...) -> FastAPI`.

Everything a handler needs hangs off `app.state.gateway` (a `Gateway`): settings, the injectable clock,
the database, authentication, rate limits, the prediction store, the gallery catalog and, once the
app has started in its event loop, the gRPC clients. No state lives in the process beyond caches and
in-flight jobs, so replicas scale freely.

Routes are public only when listed in PUBLIC_ROUTES; every other router carries the authentication
dependency, so a new route is protected by default (tests/test_gateway_auth.py enumerates them all).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import grpc
import sqlalchemy as sa
from fastapi import FastAPI, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from services.gateway.auth import Authenticator, Passwords
from services.gateway.catalog import GalleryCatalog
from services.gateway.config import GatewaySettings
from services.gateway.db import Database, migrate
from services.gateway.errors import ApiError, error_response, install_error_handlers
from services.gateway.jobs import JobRunner
from services.gateway.metrics import ACTIVE_SESSIONS
from services.gateway.middleware import GatewayMiddleware
from services.gateway.models import User
from services.gateway.ratelimit import RateLimiter
from services.gateway.searching import SearchEngine
from services.gateway.storage import PredictionStore
from vpr.cluster.clients import EmbedderClient, RouterClient

log = logging.getLogger(__name__)

Clock = Callable[[], datetime]
# Method and path of every route reachable without credentials; everything else needs a key or session.
PUBLIC_ROUTES = {("GET", "/healthz"), ("GET", "/readyz"), ("GET", "/metrics"), ("POST", "/api/v1/auth/login"),
                 ("POST", "/api/v1/auth/logout"), ("GET", "/openapi.json"), ("GET", "/docs"),
                 ("GET", "/docs/oauth2-redirect"), ("GET", "/redoc")}
ADMIN_PREFIX = "/api/v1/admin"


def utc_now() -> datetime:
    """Naive UTC (what every column stores)."""
    return datetime.now(UTC).replace(tzinfo=None)


@dataclass
class Gateway:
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

    async def read_form(self, request: Request):
        """The request's form, parsed once (Starlette caches it) under the upload limits."""
        return await request.form(max_files=self.settings.max_files_per_request + 1, max_fields=200,
                                  max_part_size=64 * 1024)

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


async def _every(interval_s: float, work) -> None:
    while True:
        try:
            await run_in_threadpool(work)
        except Exception:  # noqa: BLE001 - one failed sweep must not end the loop
            log.exception("periodic sweep failed")
        await asyncio.sleep(interval_s)


def create_app(settings: GatewaySettings, clock: Clock = utc_now) -> FastAPI:
    database = Database.connect(settings.database_url)
    passwords = Passwords(settings)
    gateway = Gateway(
        settings=settings, clock=clock, database=database,
        auth=Authenticator(database, settings, clock, passwords),
        limiter=RateLimiter(clock, settings.redis_url, settings.redis_prefix, settings.redis_timeout_s,
                            settings.redis_retry_s),
        storage=PredictionStore(settings.predictions_dir, clock),
        catalog=GalleryCatalog(settings.store_root, settings.max_pixels))

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        if settings.migrate_on_start:
            await run_in_threadpool(migrate, database.engine)
        await run_in_threadpool(gateway.ensure_first_admin)
        # grpc.aio channels belong to the loop that serves requests: made here, not in create_app.
        embedder = EmbedderClient(settings.embedder_addr, timeout_s=settings.embedder_timeout_s)
        router = RouterClient(settings.router_addr, timeout_s=settings.router_timeout_s)
        gateway.engine = SearchEngine(embedder, router, settings)
        gateway.jobs = JobRunner(gateway)
        gateway._tasks.append(asyncio.create_task(_every(settings.retention_interval_s, gateway.sweep)))
        try:
            yield
        finally:
            for task in gateway._tasks:
                task.cancel()
            await asyncio.gather(*gateway._tasks, return_exceptions=True)
            gateway._tasks.clear()
            await gateway.jobs.close()
            await embedder.close()
            await router.close()
            gateway.limiter.close()
            database.dispose()

    app = FastAPI(title="vpr gateway", version="1", lifespan=lifespan,
                  description="Visual place recognition over HTTP: where was this photo taken? "
                              "Authenticate with an API key (X-API-Key header, Bearer token or apiKey parameter) "
                              "or a web session (POST /api/v1/auth/login).")
    app.state.gateway = gateway
    install_error_handlers(app)
    app.add_middleware(GatewayMiddleware, max_request_bytes=settings.max_request_bytes)

    from services.gateway import routes_admin, routes_gallery, routes_search
    app.include_router(_public_routes(gateway))
    app.include_router(routes_search.router)
    app.include_router(routes_gallery.router)
    app.include_router(routes_admin.me_router)
    app.include_router(routes_admin.admin_router)
    from services.gateway.web import install_web
    install_web(app, gateway)  # the web pages (public shells, web.WEB_PAGES), /static and the demo lookup
    return app


class LoginRequest(BaseModel):
    username: str
    password: str


def _public_routes(gateway: Gateway):
    from fastapi import APIRouter

    router = APIRouter()
    settings = gateway.settings

    @router.get("/healthz", tags=["health"], summary="Liveness: the process answers")
    async def healthz():
        return {"status": "ok"}

    @router.get("/readyz", tags=["health"], summary="Readiness: the router and an embedder answer")
    async def readyz():
        checks = {}
        try:
            await gateway.engine.router.list_shards(timeout_s=settings.ready_timeout_s)
            checks["router"] = "ok"
        except grpc.aio.AioRpcError as error:
            checks["router"] = error.code().name
        try:
            info = await gateway.engine.embedder.info(timeout_s=settings.ready_timeout_s)
            checks["embedder"] = "ok"
            checks["model_id"] = info.model_id
        except grpc.aio.AioRpcError as error:
            checks["embedder"] = error.code().name
        ready = checks["router"] == "ok" and checks["embedder"] == "ok"
        if not ready:
            failing = [tier for tier in ("router", "embedder") if checks[tier] != "ok"]
            return error_response(503, f"not ready: {', '.join(f'{t} {checks[t]}' for t in failing)}",
                                  code="unavailable")
        return {"status": "ready", **checks}

    @router.get("/metrics", tags=["health"], summary="Prometheus metrics")
    async def metrics():
        ACTIVE_SESSIONS.set(await run_in_threadpool(gateway.auth.active_sessions))
        return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)

    @router.post("/api/v1/auth/login", tags=["auth"], summary="Log in: sets the session cookie")
    async def login(request: Request):
        credentials = await _login_credentials(request, gateway)
        await run_in_threadpool(gateway.limiter.hit, "logins", credentials.username.lower(),
                                settings.login_rate_limit, settings.login_rate_window_s)
        token, user = await run_in_threadpool(gateway.auth.login, credentials.username, credentials.password)
        response = JSONResponse({"user": {"id": user.id, "username": user.username, "role": user.role},
                                 "idle_timeout_s": settings.session_idle_s})
        # No Max-Age: the server decides expiry (sliding); SameSite=Strict keeps other sites' forms out.
        response.set_cookie(settings.session_cookie, token, httponly=True, samesite="strict",
                            secure=settings.cookie_secure, path="/")
        return response

    @router.post("/api/v1/auth/logout", tags=["auth"], summary="Log out: ends the session")
    async def logout(request: Request):
        token = request.cookies.get(settings.session_cookie)
        if token:
            await run_in_threadpool(gateway.auth.logout, token)
        response = Response(status_code=204)
        response.delete_cookie(settings.session_cookie, path="/")
        return response

    return router


async def _login_credentials(request: Request, gateway: Gateway) -> LoginRequest:
    content_type = request.headers.get("content-type", "")
    try:
        if content_type.startswith("application/json"):
            return LoginRequest.model_validate(await request.json())
        form = await gateway.read_form(request)
        return LoginRequest(username=str(form.get("username") or ""), password=str(form.get("password") or ""))
    except (ValueError, TypeError) as error:
        raise ApiError(400, f"send JSON or a form with username and password ({str(error).splitlines()[0]})",
                       field="username") from None


__all__ = ["ADMIN_PREFIX", "PUBLIC_ROUTES", "Gateway", "create_app", "utc_now"]
