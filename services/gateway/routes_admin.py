"""Users and keys. `/api/v1/me/...`: a user's own password, keys and searches. `/api/v1/admin/...`: admins list,
create, disable, enable and delete users, reset passwords, create and revoke keys, count sessions and read history.

Handlers are plain `def`: FastAPI runs them in its thread pool, where blocking database calls belong.
"""

from __future__ import annotations

from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, Depends, Query
from pydantic import BaseModel, Field

from services.gateway.deps import AdminDep, CallerDep, GatewayDep, RowId, admin_principal, current_principal
from services.gateway.errors import ApiError
from services.gateway.history import search_rows
from services.gateway.models import ApiKey, User, WebSession
from services.gateway.state import Gateway

me_router = APIRouter(prefix="/api/v1/me", dependencies=[Depends(current_principal)], tags=["me"])
admin_router = APIRouter(prefix="/api/v1/admin", dependencies=[Depends(admin_principal)], tags=["admin"])


class NewKey(BaseModel):
    # No control characters: a NUL is refused by PostgreSQL with an error of its own (a 500 rather than this
    # 422), and CR/LF or escapes in a label shown in listings and pages serve no one.
    name: str = Field("key", max_length=100, pattern=r"^[^\x00-\x1f\x7f]*$")


class PasswordChange(BaseModel):
    current_password: str
    new_password: str


class NewUser(BaseModel):
    username: str
    password: str
    role: str = "user"


class PasswordReset(BaseModel):
    password: str


def key_dict(row: ApiKey, clock) -> dict:
    return {
        "id": row.id,
        "name": row.name,
        "prefix": row.prefix,
        "created_at": _iso(row.created_at),
        "last_used_at": _iso(row.last_used_at),
        "revoked": row.revoked_at is not None,
        "revoked_at": _iso(row.revoked_at),
    }


def _iso(moment) -> str | None:
    return None if moment is None else moment.isoformat() + "Z"


def _user(db, user_id: int) -> User:
    user = db.get(User, user_id)
    if user is None:
        raise ApiError(404, f"no user {user_id}", field="user_id")
    return user


# -- the caller's own account ----------------------------------------------------------------------------
@me_router.get("", summary="Who am I")
def me(principal: CallerDep):
    return {"id": principal.user_id, "username": principal.username, "role": principal.role, "via": principal.via}


@me_router.post("/password", summary="Change my password (ends my web sessions)")
def change_password(body: PasswordChange, principal: CallerDep, gateway: GatewayDep):
    with gateway.database.session() as db:
        user = _user(db, principal.user_id)
        if not gateway.auth.passwords.verify(user.password_hash, body.current_password):
            raise ApiError(403, "the current password is wrong", field="current_password")
        gateway.auth.passwords.check_policy(body.new_password, "new_password")
        gateway.auth.set_password(db, user, body.new_password)
    return {"changed": True}


@me_router.get("/keys", summary="My API keys (never the keys themselves)")
def my_keys(principal: CallerDep, gateway: GatewayDep):
    with gateway.database.session() as db:
        rows = db.scalars(sa.select(ApiKey).where(ApiKey.user_id == principal.user_id).order_by(ApiKey.id))
        return {"keys": [key_dict(row, gateway.clock) for row in rows]}


def _create_key(gateway: Gateway, user_id: int, body: NewKey | None) -> dict:
    with gateway.database.session() as db:
        _user(db, user_id)
        row, key = gateway.auth.create_key(db, user_id, body.name if body else "key")
        return {**key_dict(row, gateway.clock), "key": key}


@me_router.post("/keys", status_code=201, summary="Create an API key: shown once, in this answer only")
def create_my_key(principal: CallerDep, gateway: GatewayDep, body: NewKey | None = None):
    return _create_key(gateway, principal.user_id, body)


@me_router.delete("/keys/{key_id}", summary="Revoke one of my API keys")
def revoke_my_key(key_id: RowId, principal: CallerDep, gateway: GatewayDep):
    return _revoke(gateway, key_id, owner=principal.user_id)


@me_router.get("/searches", summary="My last searches")
def my_searches(principal: CallerDep, gateway: GatewayDep, limit: Annotated[int, Query(ge=1, le=1000)] = 50):
    with gateway.database.session() as db:
        return {"searches": search_rows(db, principal.user_id, limit)}


def _revoke(gateway: Gateway, key_id: int, owner: int | None) -> dict:
    with gateway.database.session() as db:
        row = db.get(ApiKey, key_id)
        if row is None or (owner is not None and row.user_id != owner):
            raise ApiError(404, f"no API key {key_id}", field="key_id")
        if row.revoked_at is None:
            row.revoked_at = gateway.clock()
        return key_dict(row, gateway.clock)


# -- administration ---------------------------------------------------------------------------------------
def user_dict(db, user: User, now, idle) -> dict:
    sessions = (
        db.scalar(
            sa.select(sa.func.count())
            .select_from(WebSession)
            .where(WebSession.user_id == user.id, WebSession.last_seen_at >= now - idle)
        )
        or 0
    )
    keys = (
        db.scalar(
            sa.select(sa.func.count()).select_from(ApiKey).where(ApiKey.user_id == user.id, ApiKey.revoked_at.is_(None))
        )
        or 0
    )
    return {
        "id": user.id,
        "username": user.username,
        "role": user.role,
        "disabled": user.disabled,
        "created_at": _iso(user.created_at),
        "active_sessions": sessions,
        "active_keys": keys,
    }


@admin_router.get("/users", summary="All users, with their active sessions and keys")
def list_users(principal: AdminDep, gateway: GatewayDep):
    with gateway.database.session() as db:
        users = db.scalars(sa.select(User).order_by(User.id)).all()
        return {"users": [user_dict(db, u, gateway.clock(), gateway.auth.idle) for u in users]}


@admin_router.post("/users", status_code=201, summary="Create a user")
def create_user(body: NewUser, principal: AdminDep, gateway: GatewayDep):
    with gateway.database.session() as db:
        user = gateway.auth.create_user(db, body.username, body.password, body.role)
        return user_dict(db, user, gateway.clock(), gateway.auth.idle)


def _other_enabled_admins(db, user: User) -> int:
    return (
        db.scalar(
            sa.select(sa.func.count())
            .select_from(User)
            .where(User.role == "admin", User.disabled.is_(False), User.id != user.id)
        )
        or 0
    )


@admin_router.post("/users/{user_id}/disable", summary="Disable a user: their sessions end at once, keys stop")
def disable_user(user_id: RowId, principal: AdminDep, gateway: GatewayDep):
    with gateway.database.session() as db:
        user = _user(db, user_id)
        if user.role == "admin" and not user.disabled and _other_enabled_admins(db, user) == 0:
            raise ApiError(409, "this is the last enabled admin; enable or create another first", field="user_id")
        user.disabled = True
        gateway.auth.end_sessions(db, user.id)
        return user_dict(db, user, gateway.clock(), gateway.auth.idle)


@admin_router.post("/users/{user_id}/enable", summary="Enable a user again")
def enable_user(user_id: RowId, principal: AdminDep, gateway: GatewayDep):
    with gateway.database.session() as db:
        user = _user(db, user_id)
        user.disabled = False
        return user_dict(db, user, gateway.clock(), gateway.auth.idle)


@admin_router.delete("/users/{user_id}", summary="Delete a user with their keys, sessions and history")
def delete_user(user_id: RowId, principal: AdminDep, gateway: GatewayDep):
    with gateway.database.session() as db:
        user = _user(db, user_id)
        if user.role == "admin" and _other_enabled_admins(db, user) == 0:
            raise ApiError(409, "this is the last enabled admin; create another first", field="user_id")
        db.delete(user)
    return {"deleted": user_id}


@admin_router.post("/users/{user_id}/password", summary="Reset a user's password (ends their web sessions)")
def reset_password(user_id: RowId, body: PasswordReset, principal: AdminDep, gateway: GatewayDep):
    with gateway.database.session() as db:
        gateway.auth.set_password(db, _user(db, user_id), body.password)
    return {"reset": True}


@admin_router.get("/users/{user_id}/keys", summary="A user's API keys")
def user_keys(user_id: RowId, principal: AdminDep, gateway: GatewayDep):
    with gateway.database.session() as db:
        _user(db, user_id)
        rows = db.scalars(sa.select(ApiKey).where(ApiKey.user_id == user_id).order_by(ApiKey.id))
        return {"keys": [key_dict(row, gateway.clock) for row in rows]}


@admin_router.post(
    "/users/{user_id}/keys", status_code=201, summary="Create an API key for a user: shown once, in this answer only"
)
def create_user_key(user_id: RowId, principal: AdminDep, gateway: GatewayDep, body: NewKey | None = None):
    return _create_key(gateway, user_id, body)


@admin_router.delete("/keys/{key_id}", summary="Revoke any API key")
def revoke_key(key_id: RowId, principal: AdminDep, gateway: GatewayDep):
    return _revoke(gateway, key_id, owner=None)


@admin_router.get("/users/{user_id}/searches", summary="A user's last searches")
def user_searches(
    user_id: RowId, principal: AdminDep, gateway: GatewayDep, limit: Annotated[int, Query(ge=1, le=1000)] = 50
):
    with gateway.database.session() as db:
        _user(db, user_id)
        return {"searches": search_rows(db, user_id, limit)}


@admin_router.get("/searches", summary="The last searches of everyone")
def all_searches(principal: AdminDep, gateway: GatewayDep, limit: Annotated[int, Query(ge=1, le=1000)] = 50):
    with gateway.database.session() as db:
        return {"searches": search_rows(db, None, limit)}


@admin_router.get("/sessions", summary="How many web sessions are active")
def sessions(principal: AdminDep, gateway: GatewayDep):
    return {"active_sessions": gateway.auth.active_sessions()}


@admin_router.post("/maintenance/sweep", summary="Run the retention sweep now (saved predictions, idle sessions)")
def sweep(principal: AdminDep, gateway: GatewayDep):
    return gateway.sweep()
