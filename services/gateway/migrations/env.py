"""Alembic environment for the gateway: always run programmatically (services.gateway.db.migrate),
on the connection handed over in `config.attributes["connection"]`, never from an alembic.ini."""

from alembic import context

from services.gateway.db import VERSION_TABLE
from services.gateway.models import Base

connection = context.config.attributes["connection"]
context.configure(
    connection=connection,
    target_metadata=Base.metadata,
    version_table=VERSION_TABLE,
    render_as_batch=connection.dialect.name == "sqlite",
)  # SQLite can only ALTER by copying
with context.begin_transaction():
    context.run_migrations()
