"""A query-string reader that survives the thesis's documented URL.

Appendix B of the thesis glues the key on with a second '?': `...&num_predictions=10?apiKey=KEY`.
A strict parser reads that as num_predictions = "10?apiKey=KEY" and no key at all. No parameter of
ours has a legitimate '?' in its value (numbers, city names, URL-safe keys), so every '?' inside the
query string is read as one more '&'.

Names and values are percent-decoded once, here only: the key reader (auth.py) and the access log's
redaction (redaction.py) both read these pairs, so they cannot disagree about what a name says.
"""

from __future__ import annotations

from urllib.parse import parse_qsl

from starlette.requests import HTTPConnection

_CACHE_KEY = "vpr.lenient_query"


def lenient_pairs(raw: str) -> list[tuple[str, str]]:
    """(decoded name, decoded value) in order, blanks kept."""
    return parse_qsl(raw.replace("?", "&"), keep_blank_values=True)


def parse_lenient(raw: str) -> dict[str, list[str]]:
    values: dict[str, list[str]] = {}
    for name, value in lenient_pairs(raw):
        values.setdefault(name, []).append(value)
    return values


def query_text(scope) -> str:
    """An ASGI scope's raw query string as text (what both readers start from)."""
    return scope.get("query_string", b"").decode("utf-8", "replace")


def lenient_query(connection: HTTPConnection) -> dict[str, list[str]]:
    scope = connection.scope
    if _CACHE_KEY not in scope:
        scope[_CACHE_KEY] = parse_lenient(query_text(scope))
    return scope[_CACHE_KEY]
