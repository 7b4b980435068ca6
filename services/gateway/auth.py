"""Passwords, web sessions and API keys, and the Principal they identify (deps.py turns a request into one).

- Passwords: argon2id (argon2-cffi), rehashed on login when the cost settings changed.
- Web sessions: a random opaque cookie; the database keeps only its sha256, with the last activity.
  A session ends after `session_idle_s` without a request (sliding, 5 minutes as the thesis's GUI),
  and at once when its user is disabled. Times come from the app's injectable clock.
- API keys: `vpr_<8 hex>_<43 random chars>`, shown once at creation, stored as sha256 (a salted slow
  hash buys nothing for 256 bits of randomness, and sha256 lets a request find its key by index).
  Several per user, revocable, with the time of last use.

A key may come as `X-API-Key`, `Authorization: Bearer`, `apiKey`/`APIKey` (any ASCII case) in the (possibly
malformed) query string, or such a form field (the thesis's clients); a session as the cookie. Names are read
percent-decoded once (`api%4Bey` is `apiKey`, `api%254Bey` is not).
"""

from __future__ import annotations

import hashlib
import re
import secrets
import time
from dataclasses import dataclass
from datetime import timedelta

import sqlalchemy as sa
from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from fastapi import Request

from services.gateway.db import DATABASE_AWAY
from services.gateway.errors import ApiError
from services.gateway.models import ROLES, ApiKey, User, WebSession, username_key
from services.gateway.querystring import lenient_query
from services.gateway.redaction import KEY_TEXT

USERNAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.@-]{2,63}$")
KEY_PATTERN = re.compile(rf"^{KEY_TEXT.pattern}$")
LAST_USED_RESOLUTION = timedelta(seconds=60)  # a key's last_used_at is written at most this often
# Verifying against this keeps an unknown username as slow as a wrong password (no user enumeration by timing).
_DUMMY_PASSWORD = "not-a-real-password"


def check_username(value: str) -> str:
    if not USERNAME.fullmatch(value or ""):  # fullmatch: "$" alone would let "admin\n" through
        raise ValueError(
            f"{value!r} is not allowed; a username is 3-64 characters: letters, digits, _ . @ -, "
            "starting with a letter or digit"
        )
    return value


def is_key_field(name: str) -> bool:
    """apiKey in any ASCII case (APIKey, apikey). ASCII only: str.lower() folds the Kelvin sign to k, and
    a name no client means to send must not be read as the key."""
    return name.isascii() and name.lower() == "apikey"


def sha256_hex(value: str) -> str:
    return hashlib.sha256(value.encode()).hexdigest()


def new_api_key() -> tuple[str, str]:
    """(the key to show once, its public prefix)."""
    prefix = secrets.token_hex(4)
    return f"vpr_{prefix}_{secrets.token_urlsafe(32)}", f"vpr_{prefix}"


@dataclass(frozen=True)
class Principal:
    user_id: int
    username: str
    role: str
    via: str  # "key" or "session"
    key_id: int | None = None

    @property
    def is_admin(self) -> bool:
        return self.role == "admin"


class Passwords:
    def __init__(self, settings):
        self.min_length = settings.min_password_length
        self.hasher = PasswordHasher(
            time_cost=settings.argon2_time_cost,
            memory_cost=settings.argon2_memory_kib,
            parallelism=settings.argon2_parallelism,
        )
        self._dummy_hash = self.hasher.hash(_DUMMY_PASSWORD)

    def check_policy(self, password: str, field: str = "password") -> None:
        if not isinstance(password, str) or len(password) < self.min_length:
            raise ApiError(400, f"a password needs at least {self.min_length} characters", field=field)
        if len(password) > 1024:
            raise ApiError(400, "a password has at most 1024 characters", field=field)

    def hash(self, password: str) -> str:
        return self.hasher.hash(password)

    def verify(self, password_hash: str | None, password: str) -> bool:
        try:
            return self.hasher.verify(password_hash or self._dummy_hash, password) and password_hash is not None
        except (VerificationError, InvalidHashError):
            return False

    def needs_rehash(self, password_hash: str) -> bool:
        return self.hasher.check_needs_rehash(password_hash)


class Authenticator:
    """Sessions and keys against the database. Blocking: call from a thread (FastAPI does for sync code)."""

    def __init__(self, database, settings, clock, passwords: Passwords):
        self.database, self.settings, self.clock, self.passwords = database, settings, clock, passwords
        self.idle = timedelta(seconds=settings.session_idle_s)
        # key hash -> (time.monotonic() until which it may stand in, principal): see key_principal
        self._recent_keys: dict[str, tuple[float, Principal]] = {}

    # -- users ------------------------------------------------------------------------------------------
    def create_user(self, db, username: str, password: str, role: str = "user") -> User:
        try:
            check_username(username)
        except ValueError as error:
            raise ApiError(400, str(error), field="username") from None
        if role not in ROLES:
            raise ApiError(400, f"role {role!r} is not allowed; allowed: {', '.join(ROLES)}", field="role")
        self.passwords.check_policy(password)
        existing = db.scalar(sa.select(User.username).where(User.username_key == username_key(username)))
        if existing is not None:
            # Names that differ only in case are one name: `Admin` beside `admin` would let one pass for the other.
            same = "" if existing == username else f" (as {existing!r}; usernames ignore case)"
            raise ApiError(409, f"user {username!r} exists already{same}", field="username")
        now = self.clock()
        user = User(
            username=username,
            password_hash=self.passwords.hash(password),
            role=role,
            disabled=False,
            created_at=now,
            password_changed_at=now,
        )
        db.add(user)
        try:
            db.flush()
        except sa.exc.IntegrityError:  # created by a concurrent request since the check above
            raise ApiError(409, f"user {username!r} exists already", field="username") from None
        return user

    def set_password(self, db, user: User, password: str) -> None:
        """A new password ends the user's web sessions: whoever knew the old one is logged out."""
        self.passwords.check_policy(password)
        user.password_hash = self.passwords.hash(password)
        user.password_changed_at = self.clock()
        self.end_sessions(db, user.id)

    def end_sessions(self, db, user_id: int) -> int:
        return db.execute(sa.delete(WebSession).where(WebSession.user_id == user_id)).rowcount

    # -- login and sessions -------------------------------------------------------------------------------
    def login(self, username: str, password: str) -> tuple[str, User]:
        """A new session token for valid, enabled credentials; one error for every failure (no enumeration)."""
        with self.database.session() as db:
            # a name that could never be a username (a NUL, which PostgreSQL refuses in text) is never looked up
            known = USERNAME.fullmatch(username or "")
            user = db.scalar(sa.select(User).where(User.username_key == username_key(username))) if known else None
            valid = self.passwords.verify(user.password_hash if user else None, password)
            if not valid or user is None or user.disabled:
                raise ApiError(401, "wrong username or password, or the account is disabled")
            if self.passwords.needs_rehash(user.password_hash):
                user.password_hash = self.passwords.hash(password)
            token = secrets.token_urlsafe(32)
            now = self.clock()
            db.add(WebSession(id=sha256_hex(token), user_id=user.id, created_at=now, last_seen_at=now))
            return token, user

    def logout(self, token: str) -> None:
        with self.database.session() as db:
            db.execute(sa.delete(WebSession).where(WebSession.id == sha256_hex(token)))

    def session_principal(self, token: str) -> Principal:
        now = self.clock()
        with self.database.session() as db:
            session = db.get(WebSession, sha256_hex(token))
            if session is None:
                raise ApiError(401, "not logged in (no such session); log in again")
            if now - session.last_seen_at > self.idle:
                db.delete(session)
                raise ApiError(
                    401, f"the session expired after {self.settings.session_idle_s:g} s without activity; log in again"
                )
            user = db.get(User, session.user_id)
            if user is None or user.disabled:
                self.end_sessions(db, session.user_id)
                raise ApiError(401, "the account is disabled")
            session.last_seen_at = now  # sliding expiry
            return Principal(user.id, user.username, user.role, "session")

    def active_sessions(self) -> int:
        cutoff = self.clock() - self.idle
        with self.database.session() as db:
            return (
                db.scalar(sa.select(sa.func.count()).select_from(WebSession).where(WebSession.last_seen_at >= cutoff))
                or 0
            )

    def purge_sessions(self) -> int:
        """Delete sessions idle past the limit (they would be refused anyway)."""
        cutoff = self.clock() - self.idle
        with self.database.session() as db:
            return db.execute(sa.delete(WebSession).where(WebSession.last_seen_at < cutoff)).rowcount

    # -- API keys ---------------------------------------------------------------------------------------
    def create_key(self, db, user_id: int, name: str) -> tuple[ApiKey, str]:
        name = (name or "").strip() or "key"
        if len(name) > 100:
            raise ApiError(400, "a key name has at most 100 characters", field="name")
        key, prefix = new_api_key()
        row = ApiKey(user_id=user_id, name=name, prefix=prefix, key_hash=sha256_hex(key), created_at=self.clock())
        db.add(row)
        db.flush()
        return row, key

    def key_principal(self, key: str) -> Principal:
        """The key's principal from the database. While the database does not answer, a key that it
        confirmed within the last `key_cache_s` still authenticates (searches keep working through a
        restart); any other key gets 503 with Retry-After. A revocation therefore takes effect at once
        while the database answers, and at most `key_cache_s` late while it does not."""
        if not KEY_PATTERN.match(key):
            raise ApiError(401, "invalid API key")
        digest = sha256_hex(key)
        try:
            principal = self._key_principal_from_database(digest)
        except DATABASE_AWAY:
            until, principal = self._recent_keys.get(digest, (0.0, None))
            if principal is None or time.monotonic() > until:
                raise
            return principal
        self._recent_keys[digest] = (time.monotonic() + self.settings.key_cache_s, principal)
        if len(self._recent_keys) > 10_000:  # forget the expired rather than grow without bound
            now = time.monotonic()
            self._recent_keys = {k: v for k, v in self._recent_keys.items() if v[0] > now}
        return principal

    def _key_principal_from_database(self, digest: str) -> Principal:
        now = self.clock()
        with self.database.session() as db:
            row = db.scalar(sa.select(ApiKey).where(ApiKey.key_hash == digest))
            if row is None:
                raise ApiError(401, "invalid API key")
            if row.revoked_at is not None:
                raise ApiError(401, "this API key was revoked")
            user = db.get(User, row.user_id)
            if user is None or user.disabled:
                raise ApiError(401, "the account owning this API key is disabled")
            if row.last_used_at is None or now - row.last_used_at >= LAST_USED_RESOLUTION:
                row.last_used_at = now
            return Principal(user.id, user.username, user.role, "key", row.id)


def key_from_request(request: Request, form=None) -> str | None:
    """The API key wherever a client put it; None when it gave none."""
    header = request.headers.get("x-api-key")
    if header:
        return header.strip()
    authorization = request.headers.get("authorization", "")
    if authorization.lower().startswith("bearer "):
        return authorization[7:].strip()
    for name, values in lenient_query(request).items():
        if is_key_field(name) and values and values[-1]:
            return values[-1].strip()
    if form is not None:
        for name in form.keys():
            if is_key_field(name):
                value = form.get(name)
                if isinstance(value, str) and value:
                    return value.strip()
    return None
