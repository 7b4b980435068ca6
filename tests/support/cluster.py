"""Helpers for the shard/router tests: synthetic galleries, an event loop thread, private processes.

Galleries are published from chosen descriptors with the store's public `GalleryStore.publish`,
so no CNN is loaded.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from services.settings import DescriptorSettings
from vpr.cluster.requests import search_request
from vpr.datasets import ImageRecord
from vpr.gallery.store import GalleryStore, item_from_record
from vpr.geo import offset_to_lat_lng
from vpr.search import SearchOptions
from vpr.v1 import router_pb2

ROOT = Path(__file__).resolve().parents[2]  # the repository root (this file is tests/support/cluster.py)
MODEL_ID = "test-model-d16"
DIM = 16
# A descriptor field -> the variable every tier reads it from (VPR_ENGINE, VPR_LONG_SIDES, ...).
SHARED_NAMES = {name: field.validation_alias.choices[0] for name, field in DescriptorSettings.model_fields.items()}
CENTRES = {"turin": (45.07, 7.68), "milan": (45.46, 9.19), "rome": (41.90, 12.50)}


def unit_rows(rng: np.random.Generator, count: int, dim: int = DIM) -> np.ndarray:
    rows = rng.standard_normal((count, dim)).astype(np.float32)
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def publish(
    store: GalleryStore,
    city: str,
    descriptors: np.ndarray,
    lat,
    lng,
    *,
    model_id: str = MODEL_ID,
    tag: str = "a",
    partitions: int = 1,
    index_type: str = "flat",
) -> str:
    """Publish a version of `city` holding exactly these items, split into `partitions`; `tag` makes the item
    keys distinct per version."""
    items = [
        item_from_record(
            ImageRecord(
                path=f"/synthetic/{city}/{tag}/{i:05d}.jpg",
                lat=float(item_lat),
                lng=float(item_lng),
                city=city,
                date="2024-01",
                pano_id=f"{tag}{i}",
                crop_index=0,
                heading=0.0,
            ),
            city,
        )
        for i, (item_lat, item_lng) in enumerate(zip(lat, lng))
    ]
    return store.publish(
        city,
        items,
        np.asarray(descriptors, np.float32),
        model_id,
        index_type,
        parent=store.current_version(city),
        partitions=partitions,
    )


def random_city(rng: np.random.Generator, city: str, count: int, spread_m: float = 2000.0):
    """`count` unit descriptors at random places within ±spread_m of the city's centre."""
    east, north = rng.uniform(-spread_m, spread_m, (2, count))
    lat, lng = offset_to_lat_lng(*CENTRES[city], east, north)
    return unit_rows(rng, count), np.asarray(lat), np.asarray(lng)


def router_request(
    queries: np.ndarray, k: int = 5, *, model_id: str = MODEL_ID, circle=None, cities=(), **fields
) -> router_pb2.RouterSearchRequest:
    """The product's own request (vpr.cluster.requests), plus raw fields such as vote_groups or bypass_cache."""
    options = SearchOptions(
        k=k, center=circle[:2] if circle else None, radius_m=circle[2] if circle else None, cities=tuple(cities)
    )
    request = search_request(queries, model_id, options)
    for name, value in fields.items():
        setattr(request, name, value)
    return request


class LoopThread:
    """An asyncio loop in a thread hosting servers and async clients; sync tests (and hypothesis) drive it."""

    def __init__(self):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="test-loop", daemon=True)
        self.thread.start()

    def run(self, coroutine, timeout: float = 30.0):
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(timeout)

    def start_shard(self, settings, **seams):
        """create_server + start inside the loop (grpc.aio servers belong to the loop that made them)."""
        from services.shard.server import create_server

        async def start():
            shard = create_server(settings, **seams)
            port = shard.port
            await shard.start()
            return shard, f"127.0.0.1:{port}"

        return self.run(start())

    def start_router(self, settings):
        """create_server + start inside the loop, as start_shard; returns (router, address)."""
        from services.router.server import create_server

        async def start():
            router = create_server(settings)
            await router.start()
            return router, f"127.0.0.1:{router.port}"

        return self.run(start())

    def close(self) -> None:
        async def cancel_rest():
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        self.run(cancel_rest())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)
        self.loop.close()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_until(condition, timeout_s: float = 10.0, interval_s: float = 0.02, what: str = "condition"):
    """Poll `condition` (for states reached by other processes, not for timing); returns its value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s}s waiting for {what}")
        time.sleep(interval_s)


def health_status(address: str, service: str = "") -> int | None:
    try:
        with grpc.insecure_channel(address) as channel:
            return (
                health_pb2_grpc.HealthStub(channel)
                .Check(health_pb2.HealthCheckRequest(service=service), timeout=0.5)
                .status
            )
    except grpc.RpcError:
        return None


class TierProcess:
    """`python -m services.<tier>` on a fixed port, its output in `log_path`: killable (SIGKILL), pausable
    (SIGSTOP/SIGCONT) and restartable on the same port. Settings go in as VPR_<TIER>_<NAME> variables, the
    descriptor's (services.settings.DescriptorSettings) under the names every tier shares."""

    def __init__(
        self,
        tier: str,
        log_path: Path,
        port: int | None = None,
        ready_timeout_s: float = 60.0,
        namespace: NetworkNamespace | None = None,
        **settings,
    ):
        """`namespace`: run inside that network namespace, listening on its address."""
        prefix = f"VPR_{tier.upper()}_"
        self.tier, self.log_path, self.ready_timeout_s = tier, Path(log_path), ready_timeout_s
        self.command = [*(namespace.exec_prefix if namespace else ()), sys.executable, "-m", f"services.{tier}"]
        self.port = port or free_port()
        host = namespace.inner_ip if namespace else "127.0.0.1"
        self.address = f"{host}:{self.port}"
        if namespace:
            settings["host"] = host
        self.env = {
            **os.environ,
            f"{prefix}PORT": str(self.port),
            f"{prefix}LOG_LEVEL": "WARNING",
            **{SHARED_NAMES.get(key, f"{prefix}{key.upper()}"): str(value) for key, value in settings.items()},
        }
        self.process: subprocess.Popen | None = None
        self.starts = 0

    def ready(self) -> bool:
        if self.tier == "gateway":
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5) as connection:
                    connection.sendall(b"GET /readyz HTTP/1.0\r\n\r\n")
                    return connection.recv(32).split(b" ")[1:2] == [b"200"]
            except (OSError, IndexError):
                return False
        return health_status(self.address) == 1

    def start(self) -> TierProcess:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log:
            self.process = subprocess.Popen(self.command, cwd=ROOT, env=self.env, stdout=log, stderr=log)
        self.starts += 1
        wait_until(
            lambda: self.process.poll() is not None or self.ready(),
            self.ready_timeout_s,
            interval_s=0.1,
            what=f"{self.tier} on {self.address}",
        )
        if self.process.poll() is not None:
            raise RuntimeError(f"{self.tier} exited: {self.log_path.read_text()[-2000:]}")
        return self

    @property
    def pid(self) -> int:
        return self.process.pid

    def rss_bytes(self) -> int:
        """Resident memory now (VmRSS), for the load tests' growth check."""
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise RuntimeError(f"no VmRSS for {self.tier} pid {self.pid}")

    def kill(self) -> None:
        self.process.kill()
        self.process.wait(10)

    def pause(self) -> None:
        self.process.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        self.process.send_signal(signal.SIGCONT)

    def terminate(self) -> int:
        self.process.terminate()
        return self.process.wait(10)

    def stop(self) -> None:
        if self.process and self.process.poll() is None:
            self.resume()
            self.kill()


def shard_process(store_root: Path, city: str, port: int | None = None, **settings) -> TierProcess:
    """A shard over synthetic descriptors (no vpr model made them), its log beside the store."""
    log = Path(store_root).parent / "logs" / f"shard-{city}-{port or 'any'}-{uuid.uuid4().hex[:6]}.log"
    return TierProcess(
        "shard",
        log,
        port,
        ready_timeout_s=30,
        store_root=store_root,
        city=city,
        grace_s=0.5,
        verify_model=0,
        **settings,
    )


class NetworkNamespace:
    """A network namespace joined to this one by a veth pair (10.213.<n>.1 here, .2 inside), so a test can
    cut a process's link (`ip link set down`) as a dead switch would: no reset, packets just stop. Needs
    root; traffic stays between the two ends."""

    def __init__(self, number: int):
        self.name = f"vprt{os.getpid() % 10000}n{number}"
        self.outer, self.inner = f"{self.name}a", f"{self.name}b"
        self.outer_ip, self.inner_ip = f"10.213.{number}.1", f"10.213.{number}.2"
        self.exec_prefix = ("ip", "netns", "exec", self.name)

    def _ip(self, *arguments: str, inside: bool = False) -> None:
        command = [*(self.exec_prefix if inside else ()), "ip", *arguments]
        subprocess.run(command, check=True, capture_output=True)

    def create(self) -> NetworkNamespace:
        self.delete()
        self._ip("netns", "add", self.name)
        self._ip("link", "add", self.outer, "type", "veth", "peer", "name", self.inner)
        self._ip("link", "set", self.inner, "netns", self.name)
        self._ip("addr", "add", f"{self.outer_ip}/24", "dev", self.outer)
        self._ip("link", "set", self.outer, "up")
        self._ip("addr", "add", f"{self.inner_ip}/24", "dev", self.inner, inside=True)
        self._ip("link", "set", self.inner, "up", inside=True)
        self._ip("link", "set", "lo", "up", inside=True)
        return self

    def cut(self) -> None:
        self._ip("link", "set", self.outer, "down")

    def mend(self) -> None:
        self._ip("link", "set", self.outer, "up")

    def delete(self) -> None:
        subprocess.run(["ip", "link", "del", self.outer], capture_output=True)
        subprocess.run(["ip", "netns", "del", self.name], capture_output=True)


class PrivateRedis:
    """A throwaway redis-server on an ephemeral port: the fault tests stop and restart it, never the shared one."""

    def __init__(self, folder: Path):
        self.binary = shutil.which("redis-server")
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.folder = folder
        self.process: subprocess.Popen | None = None

    def start(self) -> PrivateRedis:
        self.process = subprocess.Popen(
            [
                self.binary,
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                "--dir",
                str(self.folder),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        wait_until(self.ping, 10, what=f"private redis on {self.port}")
        return self

    def ping(self) -> bool:
        try:
            with socket.create_connection(("127.0.0.1", self.port), timeout=0.2) as connection:
                connection.sendall(b"PING\r\n")
                return connection.recv(16).startswith(b"+PONG")
        except OSError:
            return False

    def stop(self) -> None:
        if self.process and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(10)


class PrivateMariaDB:
    """A throwaway mariadbd on an ephemeral port with its own data folder: the fault tests kill and restart
    it, never the machine's shared server. Root with an empty password, database `vpr`."""

    def __init__(self, folder: Path):
        self.folder = Path(folder) / "mariadb"
        self.port = free_port()
        self.url = f"mysql+pymysql://root@127.0.0.1:{self.port}/vpr"
        self.process: subprocess.Popen | None = None

    def start(self) -> PrivateMariaDB:
        data = self.folder / "data"
        if not data.exists():
            self.folder.mkdir(parents=True, exist_ok=True)
            subprocess.run(
                [shutil.which("mariadb-install-db"), "--no-defaults", f"--datadir={data}", "--user=root",
                 "--auth-root-authentication-method=normal", "--skip-test-db"],
                check=True, capture_output=True,
            )  # fmt: skip
        self.process = subprocess.Popen(
            [shutil.which("mariadbd"), "--no-defaults", f"--datadir={data}", f"--port={self.port}",
             "--bind-address=127.0.0.1", f"--socket={self.folder / 'sock'}", "--user=root", "--skip-name-resolve",
             f"--pid-file={self.folder / 'pid'}", f"--log-error={self.folder / 'error.log'}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        wait_until(self._create_database, 60, 0.2, f"private mariadb on {self.port}")
        return self

    def _create_database(self) -> bool:
        import pymysql

        try:
            connection = pymysql.connect(host="127.0.0.1", port=self.port, user="root", password="", connect_timeout=1)
        except pymysql.MySQLError:
            return False
        with connection:
            connection.cursor().execute("CREATE DATABASE IF NOT EXISTS vpr")
        return True

    def kill(self) -> None:
        self.process.kill()
        self.process.wait(30)

    def stop(self) -> None:
        if self.process and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(30)


class QueryStream:
    """Sends router searches back to back inside the loop thread, recording every answer or error."""

    def __init__(self, loop: LoopThread, client, requests: list, timeout_s: float = 5.0):
        self.loop, self.client, self.requests, self.timeout_s = loop, client, requests, timeout_s
        self.answers: list[tuple[float, object]] = []  # (time the request was sent, response)
        self.errors: list[BaseException] = []
        self._stop = False
        self._future = None

    async def _run(self) -> None:
        turn = 0
        while not self._stop:
            request = self.requests[turn % len(self.requests)]
            turn += 1
            sent = time.monotonic()
            try:
                self.answers.append((sent, await self.client.search(request, timeout_s=self.timeout_s)))
            except Exception as error:  # noqa: BLE001 - the tests assert there are none
                self.errors.append(error)
            await asyncio.sleep(0.002)

    def __enter__(self) -> QueryStream:
        self._future = asyncio.run_coroutine_threadsafe(self._run(), self.loop.loop)
        return self

    def __exit__(self, *exc) -> None:
        self._stop = True
        self._future.result(10)

    def wait_for(self, predicate, timeout_s: float = 15.0, what: str = "answers"):
        """Wait until `predicate(response)` holds for an answer sent after this call; returns that answer."""
        since = time.monotonic()
        found = wait_until(
            lambda: next((r for sent, r in list(self.answers) if sent >= since and predicate(r)), None) or self.errors,
            timeout_s,
            what=what,
        )
        assert not self.errors, self.errors[:3]
        return found

    def since(self, moment: float) -> list:
        return [response for sent, response in list(self.answers) if sent >= moment]
