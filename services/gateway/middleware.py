"""One ASGI middleware for what every request shares (ENGINEERING.md example 5: in one place, not in handlers):

- The origin (forwarded.py): the client's address and HTTPS, believing X-Forwarded-* from trusted proxies only.
- The security headers (headers.py): CSP, nosniff, no framing, no Referer.
- X-Request-ID: accepted when well-formed, created otherwise, returned, and set in services.runtime's
  REQUEST_ID context variable, which the gRPC clients send to the embedders and the router.
- An unexpected exception is logged once, with its traceback, and answered here as a 500 in the envelope
  that quotes the request id, with the X-Request-ID header: inside this middleware, not in Starlette's
  ServerErrorMiddleware outside it, where the id is already gone.
- A body over the limit gets 413 in the one JSON envelope: at once when its Content-Length says so,
  else when the streamed bytes pass the limit. (FastAPI's own `max_body_size` answers in plain text
  from outside our handlers, so it is not used.)
- A form that declares a multipart boundary is multipart, whatever its type says: the thesis's curl
  command sets `Content-Type: application/x-www-form-urlencoded` next to `--form`, and curl then sends
  a multipart body with that type plus `; boundary=...`.
- Metrics (requests by route and status, latency, upload bytes) and a JSON access log line whose query
  string is logged as the gateway reads it, decoded, with every secret redacted (redaction.py); cookies and
  other headers are never logged.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from services.gateway.errors import error_body
from services.gateway.forwarded import TrustedProxies, resolve_origin
from services.gateway.headers import SecurityHeaders
from services.gateway.metrics import LATENCY, REQUESTS, UPLOAD_BYTES
from services.gateway.querystring import query_text
from services.gateway.redaction import redact_query
from vpr.cluster.request_id import REQUEST_ID

log = logging.getLogger(__name__)
access_log = logging.getLogger("services.gateway.access")

REQUEST_ID_PATTERN = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


def _repair_multipart(scope: Scope) -> None:
    content_type = _header(scope, b"content-type")
    if not content_type or content_type.lower().startswith("multipart/"):
        return
    match = re.search(r"(?i);\s*boundary=(\"?)([^\";]+)\1", content_type)
    if match and content_type.lower().startswith("application/x-www-form-urlencoded"):
        fixed = f"multipart/form-data; boundary={match.group(2)}".encode("latin-1")
        scope["headers"] = [(k, fixed if k == b"content-type" else v) for k, v in scope["headers"]]


class GatewayMiddleware:
    def __init__(
        self,
        app: ASGIApp,
        max_request_bytes: int,
        proxies: TrustedProxies | None = None,
        security_headers: SecurityHeaders | None = None,
    ):
        self.app = app
        self.max_request_bytes = max_request_bytes
        self.proxies = proxies or TrustedProxies()
        self.security_headers = security_headers or SecurityHeaders()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        incoming = _header(scope, b"x-request-id")
        request_id = incoming if incoming and REQUEST_ID_PATTERN.match(incoming) else uuid.uuid4().hex
        token = REQUEST_ID.set(request_id)
        origin = resolve_origin(scope, self.proxies)
        started = time.perf_counter()
        status = 500
        received = 0
        started_response = False

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_request_bytes:  # raised inside the route: the 413 handler answers
                    raise HTTPException(413)
            return message

        async def send_with_id(message: Message) -> None:
            nonlocal status, started_response
            if message["type"] == "http.response.start":
                status, started_response = message["status"], True
                message.setdefault("headers", [])
                message["headers"] = [
                    *message["headers"],
                    (b"x-request-id", request_id.encode()),
                    *self.security_headers.for_path(scope["path"]),
                ]
            await send(message)

        try:
            _repair_multipart(scope)
            length = _header(scope, b"content-length")
            if length and length.isdigit() and int(length) > self.max_request_bytes:
                await self._too_large(send_with_id)
            else:
                await self.app(scope, counting_receive, send_with_id)
        except Exception:  # noqa: BLE001 - answered here, inside, so the 500 carries the request id
            log.exception("unhandled error on %s %s", scope["method"], scope["path"])
            if not started_response:  # else the client sees a cut-off body; nothing more can be sent
                await self._send_error(
                    send_with_id, 500, f"internal error; quote request id {request_id} when reporting it"
                )
        finally:
            elapsed = time.perf_counter() - started
            route = scope.get("route")
            label = getattr(route, "path", None) or "unmatched"
            REQUESTS.labels(label, scope["method"], str(status)).inc()
            LATENCY.labels(label, scope["method"]).observe(elapsed)
            if received:
                UPLOAD_BYTES.labels(label).inc(received)
            access_log.info(
                json.dumps(
                    {
                        "request_id": request_id,
                        "method": scope["method"],
                        "path": scope["path"],
                        "query": redact_query(query_text(scope)),
                        "status": status,
                        "ms": round(elapsed * 1000, 1),
                        "bytes_in": received,
                        "client": origin.client,
                        **({"peer": origin.peer} if origin.peer != origin.client else {}),
                        "user_id": scope.get("state", {}).get("user_id"),
                    }
                )
            )
            REQUEST_ID.reset(token)

    async def _too_large(self, send: Send) -> None:
        message = f"the request body is larger than the limit of {self.max_request_bytes} bytes"
        await self._send_error(send, 413, message, [(b"connection", b"close")])

    @staticmethod
    async def _send_error(send: Send, status: int, message: str, headers: list | None = None) -> None:
        body = json.dumps(error_body(status, message)).encode()
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    *(headers or []),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})
