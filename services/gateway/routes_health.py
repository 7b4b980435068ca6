"""Health and metrics, public (app.PUBLIC_ROUTES) so probes and Prometheus need no credentials.

/healthz says only that the process answers; /readyz asks the router and an embedder, so a load balancer
sends no searches to a replica that could not serve them; /metrics is Prometheus's text format.
"""

from __future__ import annotations

import grpc
from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool

from services.gateway.deps import GatewayDep
from services.gateway.errors import error_response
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


@router.get("/metrics", summary="Prometheus metrics")
async def metrics(gateway: GatewayDep):
    ACTIVE_SESSIONS.set(await run_in_threadpool(gateway.auth.active_sessions))
    return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)
