"""The FastAPI dependencies every router shares: the Gateway, and who is calling.

    gateway: GatewayDep      # the app's Gateway, typed
    principal: CallerDep     # any authenticated caller, or 401; then the per-caller rate limit (429)
    principal: AdminDep      # the same, and 403 unless the caller is an admin
    user_id: RowId           # a path id: an integer 1..2^31-1, else 422 naming it (never an overflow in the driver)

A router lists `Depends(current_principal)` (or `admin_principal`) among its own dependencies, so a new
route is protected by default; a handler that needs the caller asks for CallerDep as well, and FastAPI
runs the dependency once per request (its cache), so the rate limit counts the request once.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request
from starlette.concurrency import run_in_threadpool

from services.gateway.auth import Principal, key_from_request
from services.gateway.errors import ApiError
from services.gateway.forms import is_form, read_form
from services.gateway.state import Gateway, gateway_of

# The largest id the id columns hold on every database: sa.Integer is a 32-bit INTEGER on PostgreSQL and
# MySQL/MariaDB (PostgreSQL refuses a larger parameter for it: "integer out of range"), and SQLite's driver
# raises OverflowError past 2^63. Either would be a 500 for what is the client's mistake.
MAX_ROW_ID = 2**31 - 1
RowId = Annotated[int, Path(ge=1, le=MAX_ROW_ID, description="a row id, 1 to 2^31-1")]


async def get_gateway(request: Request) -> Gateway:
    # async although it awaits nothing: FastAPI would run a plain def dependency in its thread pool.
    return gateway_of(request)


GatewayDep = Annotated[Gateway, Depends(get_gateway)]


def _identify(gateway: Gateway, request: Request, key: str | None) -> Principal:
    if key:
        return gateway.auth.key_principal(key)
    token = request.cookies.get(gateway.settings.session_cookie)
    if token:
        return gateway.auth.session_principal(token)
    raise ApiError(
        401,
        "authentication required: send an API key (X-API-Key header or apiKey parameter) or log in",
        headers={"WWW-Authenticate": "Bearer"},
    )


async def current_principal(request: Request, gateway: GatewayDep) -> Principal:
    """Dependency of every protected route: who is calling, or 401; then the per-caller rate limit (429)."""
    settings = gateway.settings
    key = key_from_request(request)
    if (
        key is None
        and request.method == "POST"
        and is_form(request)
        and request.cookies.get(settings.session_cookie) is None
    ):
        # The thesis's clients put apiKey in the form; read it (Starlette caches the parsed form for the route).
        key = key_from_request(request, await read_form(request, settings))
    principal = await run_in_threadpool(_identify, gateway, request, key)
    identity = f"key{principal.key_id}" if principal.key_id is not None else f"user{principal.user_id}"
    await run_in_threadpool(
        gateway.limiter.hit, "requests", identity, settings.key_rate_limit, settings.key_rate_window_s
    )
    request.state.user_id = principal.user_id  # for the access log
    return principal


CallerDep = Annotated[Principal, Depends(current_principal)]


async def admin_principal(principal: CallerDep) -> Principal:
    if not principal.is_admin:
        raise ApiError(403, "this needs the admin role")
    return principal


AdminDep = Annotated[Principal, Depends(admin_principal)]

__all__ = [
    "MAX_ROW_ID",
    "AdminDep",
    "CallerDep",
    "GatewayDep",
    "RowId",
    "admin_principal",
    "current_principal",
    "get_gateway",
]
