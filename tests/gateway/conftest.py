"""Fixtures for the gateway tests: a fresh database per server kind (SQLite, MariaDB, PostgreSQL) and `gw`, the
app on it behind FastAPI's TestClient. The cluster behind it, `gateway_cluster`, is in tests/conftest.py."""

import pytest

from tests.support.gateway import FakeClock, FreshDatabase, GatewayHarness, gateway_settings


@pytest.fixture(scope="session", params=["sqlite", "mariadb", "postgresql"])
def gateway_databases(request, tmp_path_factory):
    databases = FreshDatabase(request.param, tmp_path_factory)
    yield databases
    databases.drop_all()


@pytest.fixture(scope="session")
def gw(gateway_databases, gateway_cluster, tmp_path_factory):
    from fastapi.testclient import TestClient

    from services.gateway.app import create_app
    from services.gateway.db import downgrade

    url = gateway_databases.new()
    clock = FakeClock()
    settings = gateway_settings(gateway_cluster, url, tmp_path_factory.mktemp("gateway-storage"))
    app = create_app(settings, clock=clock)
    with TestClient(app) as client:
        yield GatewayHarness(app, client, clock, gateway_cluster, settings, url)
    downgrade(app.state.gateway.database.engine)  # the migrations also run down, then the database goes
    app.state.gateway.database.dispose()
