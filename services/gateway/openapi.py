"""The OpenAPI schema as the gateway really answers: `install_openapi(app, public_routes, settings)`.

FastAPI documents a route's success and its 422 (as FastAPI's own HTTPValidationError, which the gateway
never sends). This rewrites the generated schema once, on first request of /openapi.json, so that it states
what the code does (tests/gateway/test_schema_conformance.py holds it with schemathesis):

- every error is the envelope of errors.py, `#/components/schemas/ErrorEnvelope`, 422 included;
- each operation lists the error statuses it can answer: 413 and 500 everywhere (GatewayMiddleware), 401/403,
  429 (the key rate limit) and 503 (the database away) wherever a caller is authenticated, 400/404/409/502/504
  where the handler or the tiers behind it give them;
- the content types that are not JSON (images, Prometheus text, a 204 without a body) are declared;
- constraints the code enforces and FastAPI cannot see (the city-name and username patterns, password length, 1..max files) are stated.
"""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from services.gateway.auth import USERNAME
from services.gateway.config import GatewaySettings
from services.gateway.models import ROLES
from vpr.gallery.store import CITY_NAME

ERROR_ENVELOPE = {
    "type": "object",
    "required": ["error"],
    "properties": {
        "error": {
            "type": "object",
            "required": ["code", "message", "field"],
            "properties": {
                "code": {"type": "string", "description": "machine-readable: invalid_argument, not_found, ..."},
                "message": {"type": "string", "description": "what is wrong and what is allowed"},
                "field": {"anyOf": [{"type": "string"}, {"type": "null"}], "description": "the field at fault"},
            },
        }
    },
}
DESCRIPTIONS = {
    400: "Invalid argument (the message names the field and what is allowed)",
    401: "Unauthenticated: no valid API key or session",
    403: "Forbidden",
    404: "Not found",
    409: "Conflict",
    413: "Request body over the size limits",
    415: "Unsupported media type",
    422: "Invalid parameter or body",
    429: "Rate limited (see Retry-After)",
    500: "Internal error (the message quotes the request id)",
    502: "A tier behind the gateway failed",
    503: "Unavailable: the account database or a tier behind the gateway (see Retry-After)",
    504: "A tier behind the gateway missed its deadline",
}
EVERYWHERE = (413, 422, 500)
AUTHENTICATED = (401, 403, 429, 503)
TIERS = (502, 503, 504)
SEARCH = (400, 409, 415, *TIERS)
# Statuses beyond those above, per (method, path); a path with parameters also answers 404.
EXTRA: dict[tuple[str, str], tuple[int, ...]] = {
    ("get", "/readyz"): (503,),
    ("get", "/metrics"): (401, 403),
    ("post", "/api/v1/auth/login"): (400, 401, 403, 415, 429, 503),
    ("post", "/api/v1/auth/logout"): (503,),
    ("post", "/api/v1/search"): SEARCH,
    ("post", "/api/v1/searchengine/search/uploadAndProcessSet"): SEARCH,
    ("post", "/api/v1/embed"): SEARCH,
    ("get", "/api/v1/cities"): TIERS,
    ("get", "/api/v1/gallery/points"): (400, 404),  # 404: a city in `cities` without a gallery
    ("get", "/api/v1/gallery/{city}/items/image"): (400,),
    ("get", "/api/v1/gallery/{city}/items/thumbnail"): (400,),
    ("get", "/api/v1/demo/queries"): (400, 404),
    ("post", "/api/v1/me/password"): (400,),
    ("post", "/api/v1/me/keys"): (400,),
    ("post", "/api/v1/admin/users"): (400, 409),
    ("post", "/api/v1/admin/users/{user_id}/password"): (400,),
    ("post", "/api/v1/admin/users/{user_id}/keys"): (400,),
    ("post", "/api/v1/admin/users/{user_id}/disable"): (409,),
    ("delete", "/api/v1/admin/users/{user_id}"): (409,),
}
# Success bodies that are not JSON.
CONTENT: dict[tuple[str, str], dict] = {
    ("get", "/metrics"): {"text/plain": {"schema": {"type": "string"}}},
    ("get", "/predictions/{folder}/{name}"): {"image/*": {"schema": {"type": "string", "format": "binary"}}},
    ("get", "/api/v1/gallery/{city}/items/image"): {"image/*": {"schema": {"type": "string", "format": "binary"}}},
    ("get", "/api/v1/gallery/{city}/items/thumbnail"): {
        "image/jpeg": {"schema": {"type": "string", "format": "binary"}}
    },
}
EMPTY = {"type": "string", "maxLength": 0}
PATTERNS = {"city": CITY_NAME.pattern}


def _error(status: int) -> dict:
    return {
        "description": DESCRIPTIONS[status],
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorEnvelope"}}},
    }


# The searches that take sequence=true, whose frames may number up to max_sequence_files.
SEQUENCE_PATHS = {"/api/v1/search", "/api/v1/searchengine/search/uploadAndProcessSet"}


def describe_truthfully(schema: dict, public_routes: set[tuple[str, str]], settings: GatewaySettings) -> dict:
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    components.pop("HTTPValidationError", None)
    components.pop("ValidationError", None)
    components["ErrorEnvelope"] = ERROR_ENVELOPE
    # The account bodies are checked by auth.py (a 400 naming the field), so FastAPI's schema cannot see it.
    password = {"minLength": settings.min_password_length}
    constraints = {
        "NewUser": {"username": {"pattern": USERNAME.pattern}, "password": password, "role": {"enum": list(ROLES)}},
        "PasswordReset": {"password": password},
        "PasswordChange": {"new_password": password},
    }
    for name, fields in constraints.items():
        for field, extra in fields.items():
            components[name]["properties"][field].update(extra)
    for path, item in schema.get("paths", {}).items():
        for method, operation in item.items():
            responses = operation.setdefault("responses", {})
            statuses = set(EVERYWHERE) | set(EXTRA.get((method, path), ()))
            if (method.upper(), path) not in public_routes:
                statuses |= set(AUTHENTICATED)
            if "{" in path:
                statuses.add(404)
            for status in sorted(statuses):
                responses[str(status)] = _error(status)
            if (method, path) in CONTENT:
                success = next(code for code in responses if code.startswith("2"))
                responses[success]["content"] = CONTENT[(method, path)]
            form = operation.get("requestBody", {}).get("content", {}).get("multipart/form-data", {})
            max_files = settings.max_files_per_request
            if path in SEQUENCE_PATHS:  # searching.read_uploads: a sequence's own limit
                max_files = max(max_files, settings.max_sequence_files)
            for field in form.get("schema", {}).get("properties", {}).values():
                if field.get("type") == "array" and field.get("items", {}).get("format") == "binary":
                    field.update(minItems=1, maxItems=max_files)  # searching.read_uploads: 1..max files
                elif "type" in field:  # searching.parse_search_params: empty counts as absent, the last one wins
                    value = {"anyOf": [{"type": field.pop("type")}, EMPTY]}
                    field["anyOf"] = [*value["anyOf"], {"type": "array", "items": value}]
            for parameter in operation.get("parameters", []):
                if parameter.get("in") == "path" and parameter["name"] in PATTERNS:
                    parameter["schema"]["pattern"] = PATTERNS[parameter["name"]]
    return schema


def install_openapi(app: FastAPI, public_routes: set[tuple[str, str]], settings: GatewaySettings) -> None:
    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title,
                version=app.version,
                description=app.description,
                routes=app.routes,
            )
            app.openapi_schema = describe_truthfully(schema, public_routes, settings)
        return app.openapi_schema

    app.openapi = openapi
