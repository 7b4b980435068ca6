"""Health and metrics, public (app.PUBLIC_ROUTES): probes and Prometheus hold no user's key.

/healthz says only that the process answers; /readyz asks the router and an embedder, so a load balancer
sends no searches to a replica that could not serve them; /metrics is Prometheus's text format. Metrics tell
who searches how often and where the tiers are slow, so they are not for everyone: with
VPR_GATEWAY_METRICS_TOKEN set, /metrics needs `Authorization: Bearer <token>` (401 otherwise); without it,
only a direct request from a loopback address reads it (403 otherwise), which is safe by default and enough
for a scraper on the same host.
"""

from __future__ import annotations

import hmac

import grpc
from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool

from services.gateway.deps import GatewayDep
from services.gateway.errors import ApiError, error_response
from services.gateway.forwarded import origin_of
from services.gateway.metrics import ACTIVE_SESSIONS

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Liveness: the process answers")
async def healthz():
    return {"status": "ok"}


@router.get("/readyz", summary="Readiness: the router and an embedder answer")
async def readyz(gateway: GatewayDep):
    settings = gateway.settings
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
        return error_response(503, f"not ready: {', '.join(f'{t} {checks[t]}' for t in failing)}", code="unavailable")
    return {"status": "ready", **checks}


def _check_metrics_access(request: Request, token) -> None:
    if token is None:
        origin = origin_of(request)
        if not origin.is_loopback or origin.forwarded:
            raise ApiError(
                403, "/metrics answers only direct loopback requests; set VPR_GATEWAY_METRICS_TOKEN to scrape remotely"
            )
        return
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), token.get_secret_value().encode()):
        raise ApiError(
            401,
            "/metrics needs Authorization: Bearer <VPR_GATEWAY_METRICS_TOKEN>",
            headers={"WWW-Authenticate": "Bearer"},
        )


@router.get("/metrics", summary="Prometheus metrics (bearer token, or loopback only without one)")
async def metrics(request: Request, gateway: GatewayDep):
    _check_metrics_access(request, gateway.settings.metrics_token)
    ACTIVE_SESSIONS.set(await run_in_threadpool(gateway.auth.active_sessions))
    return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)
