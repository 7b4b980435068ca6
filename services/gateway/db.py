"""Engine, sessions and migrations. One database URL selects SQLite, MySQL/MariaDB or PostgreSQL.

    database = Database.connect(settings.database_url)
    migrate(database.engine)                  # Alembic, programmatically, to head
    with database.session() as db: ...        # commits on success, rolls back on error

The ORM is synchronous; async handlers call it through a thread (`run_in_threadpool`), so a slow
database never blocks the event loop that also carries the gRPC calls.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.orm import Session, sessionmaker

MIGRATIONS = Path(__file__).resolve().parent / "migrations"
# Its own version table, so the gateway can share a database with other applications.
VERSION_TABLE = "gateway_alembic_version"


# The errors of a database that does not answer (down, restarting, unreachable, locked): worth a retry.
# Not DBAPIError as a whole, whose IntegrityError and DataError are answers about the request itself.
DATABASE_AWAY = (sa.exc.OperationalError, sa.exc.InterfaceError)


def create_db_engine(url: str) -> Engine:
    parsed = make_url(url)
    kwargs: dict = {"pool_pre_ping": True}
    if parsed.get_backend_name() == "sqlite":
        database = parsed.database or ""
        if database and database != ":memory:":
            Path(database).parent.mkdir(parents=True, exist_ok=True)
        # Handlers run in a thread pool; SQLite waits for the writer instead of failing at once.
        kwargs["connect_args"] = {"check_same_thread": False, "timeout": 15}
    engine = sa.create_engine(parsed, **kwargs)
    if parsed.get_backend_name() == "sqlite":

        @sa.event.listens_for(engine, "connect")
        def _sqlite_pragmas(connection, _record):  # ON DELETE CASCADE needs foreign keys on, per connection
            cursor = connection.cursor()
            cursor.execute("PRAGMA foreign_keys=ON")
            if database and database != ":memory:":
                cursor.execute("PRAGMA journal_mode=WAL")  # readers do not wait for a writer
            cursor.close()

    return engine


class Database:
    def __init__(self, engine: Engine):
        self.engine = engine
        self._sessions = sessionmaker(engine, expire_on_commit=False)

    @classmethod
    def connect(cls, url: str) -> Database:
        return cls(create_db_engine(url))

    @contextmanager
    def session(self) -> Iterator[Session]:
        with self._sessions() as db, db.begin():
            yield db

    def dispose(self) -> None:
        self.engine.dispose()


def _alembic_config(connection: sa.Connection) -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.attributes["connection"] = connection
    return config


def migrate(engine: Engine, revision: str = "head") -> None:
    """Upgrade the schema to `revision` (head by default); a no-op when it is already there."""
    with engine.begin() as connection:
        command.upgrade(_alembic_config(connection), revision)


def downgrade(engine: Engine, revision: str = "base") -> None:
    with engine.begin() as connection:
        command.downgrade(_alembic_config(connection), revision)


def head_revision() -> str:
    return ScriptDirectory(str(MIGRATIONS)).get_current_head()


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as connection:
        return MigrationContext.configure(connection, opts={"version_table": VERSION_TABLE}).get_current_revision()
