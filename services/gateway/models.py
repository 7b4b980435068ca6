"""The gateway's tables (SQLAlchemy 2 ORM). Alembic migrations in migrations/ create them; keep both in step
(tests/test_gateway_db.py compares the migrated schema with this metadata).

Times are naive UTC from the app's injectable clock, so tests can move time without sleeping. MySQL's
DATETIME drops fractions unless asked, which would make a 5-minute idle check coarse: fsp=6 there.
"""

from __future__ import annotations

from datetime import datetime

import sqlalchemy as sa
from sqlalchemy.dialects import mysql
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship, validates

Timestamp = sa.DateTime().with_variant(mysql.DATETIME(fsp=6), "mysql", "mariadb")
ROLES = ("admin", "user")


class Base(DeclarativeBase):
    pass


def username_key(username: str) -> str:
    """What makes two usernames the same one: `Admin` is `admin`. Usernames are ASCII (auth.USERNAME), where
    casefold() is lower(), the SQL the migration that added the column back-filled with."""
    return username.casefold()


class User(Base):
    __tablename__ = "gateway_users"
    __table_args__ = (
        sa.UniqueConstraint("username", name="uq_gateway_users_username"),
        sa.UniqueConstraint("username_key", name="uq_gateway_users_username_key"),
    )

    id: Mapped[int] = mapped_column(sa.Integer, primary_key=True, autoincrement=True)
    username: Mapped[str] = mapped_column(sa.String(64))  # as its owner wrote it, for display
    # The username case-folded, unique: the database itself refuses `Admin` beside `admin` on every backend
    # (a case-insensitive collation would do it on MySQL only). Set with username, never on its own.
    username_key: Mapped[str] = mapped_column(sa.String(64))
    password_hash: Mapped[str] = mapped_column(sa.String(255))
    role: Mapped[str] = mapped_column(sa.String(16))
    disabled: Mapped[bool] = mapped_column(sa.Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(Timestamp)
    password_changed_at: Mapped[datetime] = mapped_column(Timestamp)

    keys: Mapped[list[ApiKey]] = relationship(back_populates="user", cascade="all, delete-orphan", passive_deletes=True)

    @validates("username")
    def _keep_key(self, _name: str, value: str) -> str:
        self.username_key = username_key(value)
        return value


class ApiKey(Base):
    __tablename__ = "gateway_api_keys"
    __table_args__ = (sa.UniqueConstraint("key_hash", name="uq_gateway_api_keys_key_hash"),)

    id: Mapped[int] = mapped_column(sa.Integer, primary_key=True, autoincrement=True)
    user_id: Mapped[int] = mapped_column(sa.ForeignKey("gateway_users.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(sa.String(100))
    prefix: Mapped[str] = mapped_column(sa.String(16))  # shown in listings so a user can tell keys apart
    key_hash: Mapped[str] = mapped_column(sa.String(64))  # sha256 hex of the whole key
    created_at: Mapped[datetime] = mapped_column(Timestamp)
    last_used_at: Mapped[datetime | None] = mapped_column(Timestamp, nullable=True)
    revoked_at: Mapped[datetime | None] = mapped_column(Timestamp, nullable=True)

    user: Mapped[User] = relationship(back_populates="keys")


class WebSession(Base):
    __tablename__ = "gateway_sessions"

    # sha256 hex of the cookie value: a leaked table does not hand out live sessions.
    id: Mapped[str] = mapped_column(sa.String(64), primary_key=True)
    user_id: Mapped[int] = mapped_column(sa.ForeignKey("gateway_users.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[datetime] = mapped_column(Timestamp)
    last_seen_at: Mapped[datetime] = mapped_column(Timestamp, index=True)


class SearchRecord(Base):
    """One row per search (sync, thesis or job): who, when, what was asked, how long, the top answer."""

    __tablename__ = "gateway_searches"
    __table_args__ = (sa.Index("ix_gateway_searches_user_time", "user_id", "created_at"),)

    id: Mapped[int] = mapped_column(sa.Integer, primary_key=True, autoincrement=True)
    user_id: Mapped[int] = mapped_column(sa.ForeignKey("gateway_users.id", ondelete="CASCADE"))
    created_at: Mapped[datetime] = mapped_column(Timestamp)
    endpoint: Mapped[str] = mapped_column(sa.String(32))  # "v1", "thesis", "job"
    parameters: Mapped[dict] = mapped_column(sa.JSON)
    num_queries: Mapped[int] = mapped_column(sa.Integer)
    latency_ms: Mapped[float] = mapped_column(sa.Float)
    status: Mapped[str] = mapped_column(sa.String(16))  # "ok" or "error"
    error: Mapped[str | None] = mapped_column(sa.String(500), nullable=True)
    top_prediction: Mapped[dict | None] = mapped_column(sa.JSON, nullable=True)
    saved_folder: Mapped[str | None] = mapped_column(sa.String(128), nullable=True)


class SearchJob(Base):
    """An async batch search. Its state lives here, so any replica answers the polls."""

    __tablename__ = "gateway_jobs"

    id: Mapped[str] = mapped_column(sa.String(32), primary_key=True)
    user_id: Mapped[int] = mapped_column(sa.ForeignKey("gateway_users.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[datetime] = mapped_column(Timestamp)
    updated_at: Mapped[datetime] = mapped_column(Timestamp)
    status: Mapped[str] = mapped_column(sa.String(16))  # queued, running, done, failed
    total: Mapped[int] = mapped_column(sa.Integer)
    done: Mapped[int] = mapped_column(sa.Integer, default=0)
    results: Mapped[list] = mapped_column(sa.JSON)
    error: Mapped[str | None] = mapped_column(sa.String(500), nullable=True)
    search_id: Mapped[int | None] = mapped_column(sa.Integer, nullable=True)
