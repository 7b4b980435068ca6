"""Usernames unique case-insensitively: gateway_users.username_key, the username case-folded, unique.

Revision ID: 0002
Revises: 0001

Existing rows are back-filled with lower(username) (usernames are ASCII, where that is the case fold). Two
users whose names differ only in case cannot both keep their names: the upgrade stops and names them, and an
operator renames or deletes one first (MySQL/MariaDB's usual case-insensitive collation never let such a
pair in).
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    users = sa.table("gateway_users", sa.column("id", sa.Integer), sa.column("username", sa.String))
    connection = op.get_bind()
    folded = sa.func.lower(users.c.username)
    clashing = sa.select(folded).group_by(folded).having(sa.func.count() > 1)
    twins = connection.scalars(sa.select(users.c.username).where(folded.in_(clashing))).all()
    if twins:
        raise RuntimeError(
            f"usernames that differ only in case exist: {', '.join(sorted(twins))}; rename or delete all but "
            "one of each (gateway_users.username) and migrate again"
        )
    with op.batch_alter_table("gateway_users") as batch:
        batch.add_column(sa.Column("username_key", sa.String(64), nullable=True))
    keyed = sa.table("gateway_users", sa.column("username", sa.String), sa.column("username_key", sa.String))
    connection.execute(keyed.update().values(username_key=sa.func.lower(keyed.c.username)))
    with op.batch_alter_table("gateway_users") as batch:
        batch.alter_column("username_key", existing_type=sa.String(64), nullable=False)
        batch.create_unique_constraint("uq_gateway_users_username_key", ["username_key"])


def downgrade() -> None:
    with op.batch_alter_table("gateway_users") as batch:
        batch.drop_constraint("uq_gateway_users_username_key", type_="unique")
        batch.drop_column("username_key")
