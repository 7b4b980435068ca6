"""The gateway application: `create_app(settings, clock=...) -> FastAPI`.

create_app builds the Gateway (state.py), hangs it on the app, and adds the error handlers, the middleware and
the routers; the lifespan opens what belongs to the serving loop (the gRPC clients, the jobs, the retention
sweep). No state lives in the process beyond caches and in-flight jobs, so replicas scale freely.

Routes are public only when listed in PUBLIC_ROUTES; every other router carries the authentication
dependency, so a new route is protected by default (tests/test_gateway_auth.py enumerates them all).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from services.gateway import routes_admin, routes_auth, routes_gallery, routes_health, routes_search
from services.gateway.auth import Authenticator, Passwords
from services.gateway.catalog import GalleryCatalog
from services.gateway.config import GatewaySettings
from services.gateway.db import Database, migrate
from services.gateway.errors import install_error_handlers
from services.gateway.forwarded import TrustedProxies, parse_networks
from services.gateway.headers import SecurityHeaders
from services.gateway.jobs import JobRunner
from services.gateway.middleware import GatewayMiddleware
from services.gateway.openapi import install_openapi
from services.gateway.ratelimit import RateLimiter
from services.gateway.searching import SearchEngine
from services.gateway.state import Clock, Gateway, utc_now
from services.gateway.storage import PredictionStore
from services.gateway.web import install_web
from vpr.cluster.clients import EmbedderClient, RouterClient

log = logging.getLogger(__name__)

# Method and path of every route reachable without credentials; everything else needs a key or session.
PUBLIC_ROUTES = {
    ("GET", "/healthz"),
    ("GET", "/readyz"),
    ("GET", "/metrics"),
    ("POST", "/api/v1/auth/login"),
    ("POST", "/api/v1/auth/logout"),
    ("GET", "/openapi.json"),
    ("GET", "/docs"),
    ("GET", "/docs/oauth2-redirect"),
    ("GET", "/redoc"),
}
ADMIN_PREFIX = "/api/v1/admin"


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
        settings=settings,
        clock=clock,
        database=database,
        auth=Authenticator(database, settings, clock, passwords),
        limiter=RateLimiter(
            clock, settings.redis_url, settings.redis_prefix, settings.redis_timeout_s, settings.redis_retry_s
        ),
        storage=PredictionStore(settings.predictions_dir, clock),
        catalog=GalleryCatalog(settings.store_root, settings.max_pixels),
    )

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

    app = FastAPI(
        title="vpr gateway",
        version="1",
        lifespan=lifespan,
        description="Visual place recognition over HTTP: where was this photo taken? "
        "Authenticate with an API key (X-API-Key header, Bearer token or apiKey parameter) "
        "or a web session (POST /api/v1/auth/login).",
    )
    app.state.gateway = gateway  # read back through state.gateway_of (deps.GatewayDep in handlers)
    install_error_handlers(app, max_request_bytes=settings.max_request_bytes)
    app.add_middleware(
        GatewayMiddleware,
        max_request_bytes=settings.max_request_bytes,
        proxies=TrustedProxies(parse_networks(settings.trusted_proxies)),
        security_headers=SecurityHeaders(settings.map_tile_url),
    )

    app.include_router(routes_health.router)
    app.include_router(routes_auth.router)
    app.include_router(routes_search.router)
    app.include_router(routes_gallery.router)
    app.include_router(routes_admin.me_router)
    app.include_router(routes_admin.admin_router)
    install_web(app, settings)  # the web pages (public shells, web.WEB_PAGES), /static and the demo lookup
    install_openapi(app, PUBLIC_ROUTES, settings)  # the schema as the gateway really answers (errors, content types)
    return app


__all__ = ["ADMIN_PREFIX", "PUBLIC_ROUTES", "Gateway", "create_app", "utc_now"]
