"""Migrations from an empty database to head (and back) on SQLite, MariaDB and PostgreSQL; the first admin
from the environment or the CLI; settings errors that name the variable."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from services.gateway.config import GatewaySettings
from services.gateway.db import VERSION_TABLE, create_db_engine, current_revision, downgrade, head_revision, migrate
from services.gateway.models import Base
from services.settings import SettingsError, load_settings
from tests.support.cluster import ROOT
from tests.support.gateway import FakeClock, gateway_settings

TABLES = {"gateway_users", "gateway_api_keys", "gateway_sessions", "gateway_searches", "gateway_jobs"}


def test_migrations_from_an_empty_database_to_head_and_back(gateway_databases):
    engine = create_db_engine(gateway_databases.new())
    try:
        assert current_revision(engine) is None
        assert not TABLES & set(sa.inspect(engine).get_table_names())
        migrate(engine)
        assert current_revision(engine) == head_revision()
        assert TABLES <= set(sa.inspect(engine).get_table_names())
        with engine.connect() as connection:  # the migrations build exactly what the models describe
            context = MigrationContext.configure(
                connection, opts={"include_name": lambda name, kind, _: not (kind == "table" and name == VERSION_TABLE)}
            )
            differences = compare_metadata(context, Base.metadata)
        assert differences == []
        migrate(engine)  # at head already: nothing to do
        downgrade(engine)
        assert not TABLES & set(sa.inspect(engine).get_table_names())
        migrate(engine)
        assert current_revision(engine) == head_revision()
    finally:
        engine.dispose()


def test_the_username_key_migration_back_fills_and_refuses_case_twins(gateway_databases):
    from datetime import datetime

    engine = create_db_engine(gateway_databases.new())
    users = sa.table(
        "gateway_users",
        *(sa.column(c) for c in ("username", "password_hash", "role", "disabled", "created_at", "password_changed_at")),
    )

    def add(username: str) -> None:
        now = datetime(2024, 1, 1)
        with engine.begin() as connection:
            connection.execute(
                users.insert().values(
                    username=username, password_hash="x", role="user", disabled=False, created_at=now,
                    password_changed_at=now,
                )
            )  # fmt: skip

    try:
        migrate(engine, "0001")
        add("Alice.B")
        add("bob")
        migrate(engine)
        with engine.connect() as connection:
            keys = connection.execute(sa.text("SELECT username, username_key FROM gateway_users")).all()
        assert sorted(keys) == [("Alice.B", "alice.b"), ("bob", "bob")]
        downgrade(engine, "0001")
        if gateway_databases.kind == "mariadb":
            return  # its case-insensitive collation never let a pair that differs only in case in
        add("ALICE.b")
        with pytest.raises(RuntimeError, match=r"differ only in case exist: ALICE\.b, Alice\.B;"):
            migrate(engine)
        assert current_revision(engine) == "0001"
    finally:
        engine.dispose()


def test_the_first_admin_comes_from_the_environment_once(gateway_cluster, tmp_path):
    from fastapi.testclient import TestClient

    from services.gateway.app import create_app

    url = f"sqlite:///{tmp_path / 'first.db'}"
    plain = gateway_settings(gateway_cluster, url, tmp_path)
    with TestClient(create_app(plain, clock=FakeClock())) as client:  # no variables: no user, no default password
        assert client.post("/api/v1/auth/login", json={"username": "admin", "password": "admin"}).status_code == 401
    settings = gateway_settings(
        gateway_cluster, url, tmp_path, admin_username="chief", admin_password="first-start password"
    )
    with TestClient(create_app(settings, clock=FakeClock())) as client:
        login = client.post("/api/v1/auth/login", json={"username": "chief", "password": "first-start password"})
        assert login.status_code == 200 and login.json()["user"]["role"] == "admin"
    again = gateway_settings(gateway_cluster, url, tmp_path, admin_username="chief", admin_password="a changed one!")
    with TestClient(create_app(again, clock=FakeClock())) as client:  # an admin exists: nothing is overwritten
        assert (
            client.post("/api/v1/auth/login", json={"username": "chief", "password": "a changed one!"}).status_code
            == 401
        )


def test_create_admin_cli_prints_a_generated_password_to_the_terminal(tmp_path):
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    env = {
        **os.environ,
        "VPR_GATEWAY_DATABASE_URL": url,
        "VPR_GATEWAY_STORAGE_DIR": str(tmp_path),
        "VPR_GATEWAY_ARGON2_MEMORY_KIB": "64",
        "VPR_GATEWAY_ARGON2_TIME_COST": "1",
    }
    command = [sys.executable, "-m", "services.gateway", "create-admin", "--username", "boss"]
    created = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert created.returncode == 0, created.stderr
    password = created.stdout.split("password: ", 1)[1].strip()
    assert len(password) >= 20 and password not in created.stderr  # stdout only, never the (stderr) log
    from services.gateway.auth import Authenticator, Passwords
    from services.gateway.db import Database

    settings = load_settings(
        GatewaySettings, database_url=url, argon2_memory_kib=64, argon2_time_cost=1, redis_url=None
    )
    database = Database.connect(url)
    try:
        _, user = Authenticator(database, settings, FakeClock(), Passwords(settings)).login("boss", password)
        assert user.role == "admin"
    finally:
        database.dispose()
    again = subprocess.run(
        [*command[:-1], "boss", "--password-stdin"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        input="another password\n",
    )
    assert again.returncode == 1 and "exists already" in again.stderr
    broken = subprocess.run(
        command,
        cwd=ROOT,
        env={**env, "VPR_GATEWAY_MAX_FILES_PER_REQUEST": "0"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert broken.returncode == 2 and "VPR_GATEWAY_MAX_FILES_PER_REQUEST" in broken.stderr


@pytest.mark.parametrize(
    "fields, variable",
    [
        ({"database_url": "oracle://x/y"}, "VPR_GATEWAY_DATABASE_URL"),
        ({"admin_username": "chief"}, "admin_password"),
        ({"admin_username": "chief", "admin_password": "tiny-pw"}, "min_password_length"),
        ({"max_file_bytes": 10, "max_request_bytes": 5}, "max_file_bytes"),
        ({"admin_username": "x y", "admin_password": "long enough pw"}, "VPR_GATEWAY_ADMIN_USERNAME"),
    ],
)
def test_settings_errors_name_the_variable(fields, variable):
    with pytest.raises(SettingsError) as error:
        load_settings(GatewaySettings, **fields)
    assert variable in str(error.value)
    assert "tiny-pw" not in str(error.value)  # a password is never echoed
