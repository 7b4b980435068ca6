"""The request id: set by a tier when a request arrives, logged with every line, sent on every downstream call."""

from __future__ import annotations

import contextvars
import uuid

REQUEST_ID = contextvars.ContextVar("request_id", default="-")
REQUEST_ID_HEADER = "x-request-id"


def outgoing_metadata() -> tuple[tuple[str, str], ...]:
    """Metadata for a downstream call: passes the current request id on (a fresh one outside any request)."""
    request_id = REQUEST_ID.get()
    return ((REQUEST_ID_HEADER, uuid.uuid4().hex if request_id == "-" else request_id),)
