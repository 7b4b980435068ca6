"""Users, API keys, web sessions, search history, async search jobs.

Revision ID: 0001
Revises:
"""

import sqlalchemy as sa
from alembic import op

from services.gateway.models import Timestamp

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "gateway_users",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("username", sa.String(64), nullable=False),
        sa.Column("password_hash", sa.String(255), nullable=False),
        sa.Column("role", sa.String(16), nullable=False),
        sa.Column("disabled", sa.Boolean, nullable=False),
        sa.Column("created_at", Timestamp, nullable=False),
        sa.Column("password_changed_at", Timestamp, nullable=False),
        sa.UniqueConstraint("username", name="uq_gateway_users_username"),
    )
    op.create_table(
        "gateway_api_keys",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("user_id", sa.Integer, sa.ForeignKey("gateway_users.id", ondelete="CASCADE"), nullable=False),
        sa.Column("name", sa.String(100), nullable=False),
        sa.Column("prefix", sa.String(16), nullable=False),
        sa.Column("key_hash", sa.String(64), nullable=False),
        sa.Column("created_at", Timestamp, nullable=False),
        sa.Column("last_used_at", Timestamp, nullable=True),
        sa.Column("revoked_at", Timestamp, nullable=True),
        sa.UniqueConstraint("key_hash", name="uq_gateway_api_keys_key_hash"),
    )
    op.create_index("ix_gateway_api_keys_user_id", "gateway_api_keys", ["user_id"])
    op.create_table(
        "gateway_sessions",
        sa.Column("id", sa.String(64), primary_key=True),
        sa.Column("user_id", sa.Integer, sa.ForeignKey("gateway_users.id", ondelete="CASCADE"), nullable=False),
        sa.Column("created_at", Timestamp, nullable=False),
        sa.Column("last_seen_at", Timestamp, nullable=False),
    )
    op.create_index("ix_gateway_sessions_user_id", "gateway_sessions", ["user_id"])
    op.create_index("ix_gateway_sessions_last_seen_at", "gateway_sessions", ["last_seen_at"])
    op.create_table(
        "gateway_searches",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("user_id", sa.Integer, sa.ForeignKey("gateway_users.id", ondelete="CASCADE"), nullable=False),
        sa.Column("created_at", Timestamp, nullable=False),
        sa.Column("endpoint", sa.String(32), nullable=False),
        sa.Column("parameters", sa.JSON, nullable=False),
        sa.Column("num_queries", sa.Integer, nullable=False),
        sa.Column("latency_ms", sa.Float, nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("error", sa.String(500), nullable=True),
        sa.Column("top_prediction", sa.JSON, nullable=True),
        sa.Column("saved_folder", sa.String(128), nullable=True),
    )
    op.create_index("ix_gateway_searches_user_time", "gateway_searches", ["user_id", "created_at"])
    op.create_table(
        "gateway_jobs",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column("user_id", sa.Integer, sa.ForeignKey("gateway_users.id", ondelete="CASCADE"), nullable=False),
        sa.Column("created_at", Timestamp, nullable=False),
        sa.Column("updated_at", Timestamp, nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("total", sa.Integer, nullable=False),
        sa.Column("done", sa.Integer, nullable=False),
        sa.Column("results", sa.JSON, nullable=False),
        sa.Column("error", sa.String(500), nullable=True),
        sa.Column("search_id", sa.Integer, nullable=True),
    )
    op.create_index("ix_gateway_jobs_user_id", "gateway_jobs", ["user_id"])


def downgrade() -> None:
    for table in ("gateway_jobs", "gateway_searches", "gateway_sessions", "gateway_api_keys", "gateway_users"):
        op.drop_table(table)
