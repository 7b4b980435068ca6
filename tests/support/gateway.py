"""Helpers for the gateway tests: one real cluster per session, one gateway per database.

The fixtures built from these live in conftest.py files: `gateway_cluster` in tests/conftest.py (the gateway,
web and re-ranking tests share it), `gateway_databases` and `gw` in tests/gateway/conftest.py.

- `gateway_cluster`: a real embedder (torch, 64 px input, one thread), one shard per city and a router,
  all gRPC on ephemeral ports in one loop thread; the tiny galleries are embedded through that embedder,
  so a gallery image searched as a query finds itself.
- `gateway_databases`: parametrised over SQLite, MariaDB and PostgreSQL. Each run gets a database of
  its own (a fresh MariaDB database, a fresh PostgreSQL schema in `test`), dropped at the end, so
  parallel runs never meet. A server that does not answer is skipped, unless VPR_TEST_REQUIRE_DATABASES=1
  (CI) makes that a failure.
- `gw`: the app on that database through FastAPI's TestClient, with a FakeClock and user factories.
- `serve_app(app, settings)`: the app behind a real uvicorn on 127.0.0.1, configured as `python -m services.gateway`
  configures it, for tests that need real sockets (client addresses, curl).
"""

from __future__ import annotations

import io
import os
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

import pytest

ADMIN_URLS = {
    "mariadb": os.environ.get("VPR_TEST_MYSQL_URL", "mysql+pymysql://root@127.0.0.1:3306/test"),
    "postgresql": os.environ.get("VPR_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"),
}
CITY_CENTRES = {"turin": (45.07, 7.68), "milan": (45.46, 9.19)}
ITEMS_PER_CITY = 8
CLUSTER_LONG_SIDES = (64, 96)  # the test cluster's multi-scale descriptor (the product serves 320+512)
PASSWORD = "correct horse battery"
METRICS_TOKEN = "metrics-token-for-the-tests"


class FakeClock:
    """The app's clock: naive UTC that moves only when a test says so."""

    def __init__(self, start: datetime = datetime(2024, 3, 1, 12, 0, 0)):
        self.now = start

    def __call__(self) -> datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += timedelta(seconds=seconds)


def jpeg_bytes(pixels) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, "JPEG", quality=92)
    return buffer.getvalue()


def publish_tiny_gallery(store, images_root: Path, embedder) -> tuple[dict, str, int]:
    """ITEMS_PER_CITY textured images per city of CITY_CENTRES, embedded by `embedder` (a blocking
    embedder client: real descriptors, so a gallery image searched as a query finds itself), published
    with two POIs each. Returns ({city: [(item, path)]}, model id, descriptor dim)."""
    import numpy as np

    from tests.support.factories import textured_image
    from vpr.datasets import ImageRecord
    from vpr.gallery.store import item_from_record
    from vpr.geo import offset_to_lat_lng
    from vpr.poi import PoiTable

    items = {}
    for city_index, (city, (lat0, lng0)) in enumerate(CITY_CENTRES.items()):
        folder = images_root / city
        folder.mkdir(parents=True)
        records = []
        for i in range(ITEMS_PER_CITY):
            path = folder / f"{city}_{i:02d}.jpg"
            path.write_bytes(jpeg_bytes(textured_image(100 * city_index + i, 96, 128)))
            lat, lng = offset_to_lat_lng(lat0, lng0, (i % 4) * 150.0, (i // 4) * 150.0)
            records.append(
                ImageRecord(
                    path=str(path),
                    lat=float(lat),
                    lng=float(lng),
                    city=city,
                    date="2016-09",
                    pano_id=f"{city[0]}{i}",
                    crop_index=i % 7,
                    heading=45.0 * (i % 8),
                    pano_path=str(folder / f"pano{i}.jpg"),
                )
            )
        embedding = embedder.embed([Path(r.path).read_bytes() for r in records], names=[r.path for r in records])
        pois = PoiTable(
            [f"{city.title()} Centrale", f"{city.title()} Porta"],
            ["metro", "metro"],
            np.array([lat0, lat0 + 0.002]),
            np.array([lng0, lng0 + 0.002]),
        )
        city_items = [item_from_record(r, city) for r in records]
        store.publish(city, city_items, embedding.descriptors, embedding.model_id, "flat", pois)
        items[city] = [(item, Path(item["path"])) for item in city_items]
    return items, embedding.model_id, int(embedding.descriptors.shape[1])


# -- databases ----------------------------------------------------------------------------------------------
class FreshDatabase:
    """Creates and drops private databases (schemas) on one server kind."""

    def __init__(self, kind: str, tmp_path_factory):
        self.kind = kind
        self.tmp = tmp_path_factory
        self.created: list[str] = []
        self.admin = None
        if kind != "sqlite":
            import sqlalchemy as sa

            self.admin = sa.create_engine(ADMIN_URLS[kind], isolation_level="AUTOCOMMIT")
            try:
                with self.admin.connect() as connection:
                    connection.execute(sa.text("SELECT 1"))
            except Exception as error:  # noqa: BLE001 - any driver error means "not reachable"
                self.admin.dispose()
                message = f"{kind} at {ADMIN_URLS[kind]} is not reachable: {str(error).splitlines()[0]}"
                if os.environ.get("VPR_TEST_REQUIRE_DATABASES") == "1":
                    pytest.fail(message)
                pytest.skip(message)

    def new(self) -> str:
        import sqlalchemy as sa
        from sqlalchemy.engine import make_url

        name = f"vpr_gw_{uuid.uuid4().hex[:10]}"
        if self.kind == "sqlite":
            return f"sqlite:///{self.tmp.mktemp('sqlite') / 'gateway.db'}"
        with self.admin.connect() as connection:
            if self.kind == "mariadb":
                connection.execute(sa.text(f"CREATE DATABASE {name} CHARACTER SET utf8mb4"))
            else:
                connection.execute(sa.text(f"CREATE SCHEMA {name}"))
        self.created.append(name)
        url = make_url(ADMIN_URLS[self.kind])
        if self.kind == "mariadb":
            url = url.set(database=name)
        else:  # one schema of the `test` database, first on the search path
            url = url.update_query_dict({"options": f"-csearch_path={name}"})
        return url.render_as_string(hide_password=False)

    def drop_all(self) -> None:
        if self.admin is None:
            return
        import sqlalchemy as sa

        with self.admin.connect() as connection:
            for name in self.created:
                statement = (
                    f"DROP DATABASE IF EXISTS {name}"
                    if self.kind == "mariadb"
                    else f"DROP SCHEMA IF EXISTS {name} CASCADE"
                )
                connection.execute(sa.text(statement))
        self.admin.dispose()


# -- the cluster ---------------------------------------------------------------------------------------------
@dataclass
class Cluster:
    loop: object
    embedder_addr: str
    router_addr: str
    store_root: Path
    model_id: str
    descriptor_dim: int
    items: dict  # city -> list of (item dict, image path)


# -- the gateway ---------------------------------------------------------------------------------------------
@dataclass
class GatewayUser:
    id: int
    username: str
    password: str
    key: str
    key_id: int
    role: str

    @property
    def headers(self) -> dict:
        return {"X-API-Key": self.key}


class GatewayHarness:
    """The app behind a TestClient, its clock, and quick ways to make users and sessions."""

    def __init__(self, app, client, clock: FakeClock, cluster: Cluster, settings, database_url: str):
        self.app, self.client, self.clock, self.cluster = app, client, clock, cluster
        self.settings, self.database_url = settings, database_url
        self.gateway = app.state.gateway

    def user(self, role: str = "user", password: str = PASSWORD) -> GatewayUser:
        auth = self.gateway.auth
        username = f"{role}-{uuid.uuid4().hex[:8]}"
        with self.gateway.database.session() as db:
            user = auth.create_user(db, username, password, role)
            row, key = auth.create_key(db, user.id, "test")
            return GatewayUser(user.id, username, password, key, row.id, role)

    def login(self, user: GatewayUser) -> dict:
        """Log in; returns the Cookie header to send (the client's own jar is kept empty on purpose)."""
        response = self.client.post("/api/v1/auth/login", json={"username": user.username, "password": user.password})
        assert response.status_code == 200, response.text
        token = response.cookies[self.settings.session_cookie]
        self.client.cookies.clear()
        return {"Cookie": f"{self.settings.session_cookie}={token}"}

    def query_image(self, city: str = "turin", index: int = 3) -> tuple[bytes, dict]:
        item, path = self.cluster.items[city][index]
        return path.read_bytes(), item

    def search(self, user: GatewayUser, images: list[bytes], **params):
        files = [("files", (f"q{i}.jpg", data, "image/jpeg")) for i, data in enumerate(images)]
        return self.client.post(
            "/api/v1/search", headers=user.headers, data={k: str(v) for k, v in params.items()}, files=files
        )


def gateway_settings(cluster: Cluster, database_url: str, storage: Path, **overrides):
    from services.gateway.config import GatewaySettings
    from services.settings import load_settings

    fields = dict(
        database_url=database_url,
        storage_dir=storage,
        store_root=cluster.store_root,
        embedder_addr=cluster.embedder_addr,
        router_addr=cluster.router_addr,
        redis_prefix=f"vpr:gateway:test:{uuid.uuid4().hex[:8]}:",
        argon2_time_cost=1,
        argon2_memory_kib=64,
        argon2_parallelism=1,  # cheap hashes: CPU is shared
        login_rate_limit=5,
        login_rate_window_s=60,
        key_rate_limit=100_000,
        max_files_per_request=4,
        max_sequence_files=8,
        max_file_bytes=1_000_000,
        max_request_bytes=2_000_000,
        max_pixels=1_000_000,
        prediction_retention_days=7,
        retention_interval_s=3600,
        metrics_token=METRICS_TOKEN,
    )
    fields.update(overrides)
    return load_settings(GatewaySettings, **fields)


@contextmanager
def serve_app(app, settings) -> Iterator[str]:
    """Serve `app` with uvicorn as the gateway's __main__ does, on 127.0.0.1 and a free port; yields the base URL."""
    import uvicorn

    from services.gateway.__main__ import uvicorn_config
    from tests.support.cluster import free_port, wait_until

    port = free_port()
    server = uvicorn.Server(uvicorn_config(app, settings.model_copy(update={"host": "127.0.0.1", "port": port})))
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    wait_until(lambda: server.started or not thread.is_alive(), 30, what="uvicorn to start")
    assert server.started, "the gateway did not start"
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(15)
