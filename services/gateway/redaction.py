"""What counts as a secret, and hiding it: one rule for the access log and for the 422 messages.

A parameter name is secret when, case-folded and stripped of everything but letters and digits, it contains
one of SECRET_WORDS: `apiKey`, `APIKey`, `api_key`, `X-Api-Key`, `password`, `new_password`, `token`.
Names are judged after percent-decoding, exactly as the readers decode them (querystring.lenient_pairs):
a client that writes `api%4Bey` is read as `apiKey`, so it must be redacted as `apiKey` too. Any value that
has the shape of one of our API keys is hidden as well, whatever its name: a key sent under a name we do not
read (`api%254Bey`, decoded once to `api%4Bey`) is still the client's key.
"""

from __future__ import annotations

import re
from urllib.parse import quote

from services.gateway.querystring import lenient_pairs

REDACTED = "[REDACTED]"
SECRET_WORDS = ("apikey", "password", "token", "secret")
# An API key anywhere in a text (auth.KEY_PATTERN is the same shape, anchored).
KEY_TEXT = re.compile(r"vpr_[0-9a-f]{8}_[A-Za-z0-9_-]{43}")
_NOT_ALNUM = re.compile(r"[^0-9a-z]")
# Kept readable in the log; everything else is percent-encoded again, so a line is one unambiguous query.
_SAFE = "/:,;@$!*'()[]"


def is_secret_name(name: str) -> bool:
    folded = _NOT_ALNUM.sub("", name.casefold())
    return any(word in folded for word in SECRET_WORDS)


def _shown(text: str) -> str:
    return KEY_TEXT.sub(REDACTED, quote(text, safe=_SAFE))


def redact_query(raw: str) -> str:
    """The query string as the gateway reads it (decoded, `?` read as `&`), secrets replaced by [REDACTED]."""
    return "&".join(
        f"{_shown(name)}={REDACTED if is_secret_name(name) else _shown(value)}" for name, value in lenient_pairs(raw)
    )
