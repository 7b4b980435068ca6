"""One JSON error envelope for every failure: {"error": {"code", "message", "field"}}.

Domain errors (vpr.errors), gRPC statuses from the tiers behind us, FastAPI's validation errors and
Starlette's HTTP errors (404, 405, 413) all end here, so a client parses one shape. A message names
the field and says what is allowed. Unexpected exceptions are answered by GatewayMiddleware, which knows
the request id.
"""

from __future__ import annotations

import logging

import grpc
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from services.gateway.db import DATABASE_AWAY
from services.gateway.redaction import is_secret_name
from vpr.cluster.channels import error_field
from vpr.errors import InputError, ModelMismatchError, NotFoundError, VPRError

log = logging.getLogger(__name__)
DATABASE_RETRY_S = 5  # Retry-After while the database is away: about a restart's length

CODES = {
    400: "invalid_argument",
    401: "unauthenticated",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "too_large",
    415: "unsupported_media_type",
    422: "invalid_argument",
    429: "rate_limited",
    500: "internal",
    502: "bad_gateway",
    503: "unavailable",
    504: "deadline_exceeded",
}

# How a downstream tier's gRPC status reaches an HTTP client.
GRPC_TO_HTTP = {
    grpc.StatusCode.INVALID_ARGUMENT: 400,
    grpc.StatusCode.NOT_FOUND: 404,
    grpc.StatusCode.FAILED_PRECONDITION: 409,
    grpc.StatusCode.RESOURCE_EXHAUSTED: 503,
    grpc.StatusCode.UNAVAILABLE: 503,
    grpc.StatusCode.DEADLINE_EXCEEDED: 504,
}


class ApiError(Exception):
    def __init__(
        self,
        status: int,
        message: str,
        *,
        field: str | None = None,
        code: str | None = None,
        headers: dict[str, str] | None = None,
    ):
        super().__init__(message)
        self.status, self.message, self.field = status, message, field
        self.code = code or CODES.get(status, "error")
        self.headers = headers or {}


def error_body(status: int, message: str, field: str | None = None, code: str | None = None) -> dict:
    return {"error": {"code": code or CODES.get(status, "error"), "message": message, "field": field}}


def error_response(
    status: int, message: str, field: str | None = None, code: str | None = None, headers: dict[str, str] | None = None
) -> JSONResponse:
    return JSONResponse(error_body(status, message, field, code), status_code=status, headers=headers)


def from_vpr_error(error: VPRError) -> ApiError:
    status = 404 if isinstance(error, NotFoundError) else 409 if isinstance(error, ModelMismatchError) else 400
    message = error.message if not error.source else f"{error.source}: {error.message}"
    return ApiError(status, message, field=error.field)


def from_grpc_error(error: grpc.aio.AioRpcError, tier: str) -> ApiError:
    status = GRPC_TO_HTTP.get(error.code(), 502)
    details = error.details() or error.code().name
    headers = {"Retry-After": "1"} if error.code() == grpc.StatusCode.RESOURCE_EXHAUSTED else None
    if status >= 500:
        log.warning("%s answered %s: %s", tier, error.code().name, details)
        return ApiError(status, f"the {tier} tier answered {error.code().name}: {details}", headers=headers)
    return ApiError(status, details, field=error_field(error), headers=headers)


def _validation_field(loc: tuple) -> str | None:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header", "cookie", "form")]
    return ".".join(parts) or None


def install_error_handlers(app: FastAPI, *, max_request_bytes: int) -> None:
    """The handlers that put every failure in the envelope; the limit is the one GatewayMiddleware enforces."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, error: ApiError):
        return error_response(error.status, error.message, error.field, error.code, error.headers)

    @app.exception_handler(VPRError)
    async def _vpr_error(request: Request, error: VPRError):
        api = from_vpr_error(error)
        return error_response(api.status, api.message, api.field)

    async def _database(request: Request, error: Exception):
        # A database that restarts or is away is a wait, not our failure: the pool reconnects by itself
        # (pool_pre_ping), so the client is told to retry, never shown a 500 or left hanging.
        log.warning("database unavailable on %s %s: %s", request.method, request.url.path, str(error).splitlines()[0])
        return error_response(
            503, "the account database is unavailable; retry shortly", headers={"Retry-After": str(DATABASE_RETRY_S)}
        )

    for away in DATABASE_AWAY:
        app.add_exception_handler(away, _database)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, error: RequestValidationError):
        problems = error.errors()
        first = problems[0] if problems else {"loc": (), "msg": "invalid request"}
        field = _validation_field(tuple(first.get("loc", ())))
        message = first.get("msg", "invalid request")
        # The value helps a client see its mistake, except where it is a secret (a password, a key, a token):
        # an error body is logged and shown by clients that would never print the secret itself.
        echo = field is not None and not any(is_secret_name(str(part)) for part in first.get("loc", ()))
        if (
            echo
            and "input" in first
            and first.get("type") != "missing"
            and not isinstance(first["input"], (dict, list))
        ):
            message = f"{message} (got {first['input']!r})"
        if len(problems) > 1:
            message += f" (and {len(problems) - 1} more problem{'s' if len(problems) > 2 else ''})"
        return error_response(422, message, field)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, error: StarletteHTTPException):
        message = error.detail if isinstance(error.detail, str) else str(error.detail)
        headers = getattr(error, "headers", None)
        if error.status_code == 413:
            message = f"the request body is larger than the limit of {max_request_bytes} bytes"
        if error.status_code == 405:
            headers = {**(headers or {}), "Allow": allowed_methods(request)}
        return error_response(error.status_code, message, headers=headers)


def allowed_methods(request: Request) -> str:
    """Every method some route serves at this path. Starlette's 405 names only the first route that matched the
    path, so `OPTIONS /api/v1/me/keys` said `Allow: GET` though POST is served there too."""
    methods: set[str] = set()
    for route in request.app.router.routes:
        match, _ = route.matches({**request.scope, "method": "NO-SUCH-METHOD"})  # so a path match is PARTIAL
        if match is Match.PARTIAL and getattr(route, "methods", None):
            methods |= route.methods
    return ", ".join(sorted(methods))


__all__ = ["ApiError", "InputError", "error_response", "from_grpc_error", "from_vpr_error", "install_error_handlers"]
