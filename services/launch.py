"""One command for the whole cluster on one machine: `python -m services.launch` (what `make demo` runs).

It starts embedder ×N, builds the demo gallery through them if it is missing (a later start
reuses it), starts one shard per city, the router and the HTTP gateway, waits until every tier
is ready, prints where to connect (with a fresh demo login and API key), restarts a tier that
crashes (with backoff, saying so), and stops everything cleanly on Ctrl-C. Redis at 127.0.0.1:6379 is
used for the router's cache when it answers; otherwise the router caches in process.

Every tier reads the one configuration file (--config, default $VPR_CONFIG or deploy/vpr.toml, as compose
and Kubernetes do); the launcher sets only what differs per process (ports, paths, a shard's city) in
each one's environment, which overrides the file.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import redis

from services.probe import is_serving
from services.settings import CONFIG_ENV, ConfigFile
from vpr.api import VPR
from vpr.cluster.remote import RemoteEmbedder
from vpr.cluster.tls import blocking_channel
from vpr.demo import build_demo
from vpr.gallery.store import GalleryStore

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "deploy" / "vpr.toml"
RESTART_BACKOFF_S = (1.0, 30.0)  # first wait before restarting a crashed tier, and the longest
RESTART_RESET_S = 60.0  # a tier up this long is healthy again: its next crash waits the first backoff


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def redis_reachable(url: str) -> bool:
    try:
        return bool(redis.Redis.from_url(url, socket_timeout=0.5, socket_connect_timeout=0.5).ping())
    except (redis.RedisError, OSError):
        return False


def wait_http_ready(url: str, process: subprocess.Popen, name: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"{name} exited with code {process.returncode}; see its log")
        try:
            if httpx.get(url, timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{name} at {url} not ready after {timeout_s:.0f}s")


def demo_api_key(base_url: str, username: str, password: str) -> tuple[int, str]:
    """Log the demo admin in and make an API key for the curl examples: (user id, key)."""
    with httpx.Client(base_url=base_url, timeout=10.0) as client:
        client.post("/api/v1/auth/login", json={"username": username, "password": password}).raise_for_status()
        user_id = client.get("/api/v1/me").raise_for_status().json()["id"]
        key = client.post("/api/v1/me/keys", json={"name": "demo"}).raise_for_status().json()["key"]
    return user_id, key


def wait_serving(address: str, process: subprocess.Popen, name: str, timeout_s: float) -> None:
    """Poll grpc.health.v1 until SERVING; fail fast if the process died."""
    deadline = time.monotonic() + timeout_s
    with blocking_channel(address, []) as channel:  # mutual TLS too, when VPR_TLS_* name the files
        while time.monotonic() < deadline:
            if process.poll() is not None:
                raise RuntimeError(f"{name} exited with code {process.returncode}; see its log")
            if is_serving(channel):
                return
            time.sleep(0.2)
    raise TimeoutError(f"{name} at {address} not SERVING after {timeout_s:.0f}s")


@dataclass
class Tier:
    """One started process of the cluster and how to start it again."""

    name: str
    module: str
    env: dict[str, str]
    process: subprocess.Popen
    started_at: float = field(default_factory=time.monotonic)
    backoff_s: float = RESTART_BACKOFF_S[0]
    restart_at: float | None = None  # when a crashed process is due to start again


@dataclass
class Cluster:
    logs: Path
    env: dict[str, str] = field(default_factory=dict)  # every tier's, under its own
    tiers: list[Tier] = field(default_factory=list)
    metrics: bool = False  # give every gRPC tier a Prometheus /metrics port (the gateway serves its own)
    metrics_urls: dict[str, str] = field(default_factory=dict)  # tier name → its /metrics

    @property
    def processes(self) -> list[tuple[str, subprocess.Popen]]:
        return [(tier.name, tier.process) for tier in self.tiers]

    def _spawn(self, module: str, env: dict[str, str], name: str) -> subprocess.Popen:
        self.logs.mkdir(parents=True, exist_ok=True)
        with open(self.logs / f"{name}.log", "ab") as log:
            return subprocess.Popen(
                [sys.executable, "-m", module],
                env={**os.environ, **self.env, **env},
                cwd=ROOT,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

    def start(self, name: str, module: str, env: dict[str, str]) -> subprocess.Popen:
        if self.metrics and module != "services.gateway":
            port = free_port()
            env = {**env, f"VPR_{module.rsplit('.', 1)[-1].upper()}_METRICS_PORT": str(port)}
            self.metrics_urls[name] = f"http://127.0.0.1:{port}/metrics"
        tier = Tier(name, module, env, self._spawn(module, env, name))
        self.tiers.append(tier)
        return tier.process

    def supervise(self, now: float | None = None) -> None:
        """Start again, on the same port, a tier whose process exited, after a backoff that doubles per crash
        (RESTART_BACKOFF_S) and resets once the tier has run RESTART_RESET_S; says so on stderr. The other
        tiers keep running: replicas and retries cover the gap (the router redials a shard by itself)."""
        now = time.monotonic() if now is None else now
        for tier in self.tiers:
            if tier.process.poll() is None:
                if now - tier.started_at >= RESTART_RESET_S:
                    tier.backoff_s = RESTART_BACKOFF_S[0]
                continue
            if tier.restart_at is None:
                tier.restart_at = now + tier.backoff_s
                print(
                    f"{tier.name} exited with code {tier.process.returncode}; restarting it in {tier.backoff_s:g}s "
                    f"(see {self.logs / (tier.name + '.log')})",
                    file=sys.stderr,
                    flush=True,
                )
            elif now >= tier.restart_at:
                tier.process, tier.started_at, tier.restart_at = (
                    self._spawn(tier.module, tier.env, tier.name),
                    now,
                    None,
                )
                tier.backoff_s = min(tier.backoff_s * 2, RESTART_BACKOFF_S[1])
                print(f"{tier.name} restarted (pid {tier.process.pid})", file=sys.stderr, flush=True)

    def stop(self, grace_s: float = 10.0) -> None:
        for _, process in self.processes:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for name, process in self.processes:
            try:
                process.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                print(f"{name} did not stop in time: killing it", file=sys.stderr)
                process.kill()
                process.wait()


def _interrupt(signum, frame):
    raise KeyboardInterrupt


@dataclass
class Started:
    """What `start` brought up: where each tier answers, and the demo's fresh login."""

    cities: list[str]
    embedders: str  # comma-separated addresses
    router: str
    gateway: str  # URL
    password: str
    user_id: int
    key: str
    add_shard: Callable[[str], str]  # starts a shard for a city built later; returns its address
    registry: str | None  # with Redis, a city built later is found and gets a shard


def start(args, cluster: Cluster) -> Started:
    """Every tier of `cluster` up and ready, the demo gallery built first if `args.store` lacks it."""
    store, data = Path(args.store), Path(args.data)
    started = time.monotonic()
    # With Redis, shards also register there and the router reads the registrations, so a city built
    # into the store later (e.g. by `vpr eval --database`) gets a shard while the cluster runs; the
    # embedders share their descriptors there and the router its answers.
    registry = args.redis_url if redis_reachable(args.redis_url) else None
    registry_prefix = f"vpr:demo:{secrets.token_hex(4)}:shard:"  # this launch's own: no stale entries
    embedders = []
    for index in range(args.embedders):
        port = free_port()
        env = {
            "VPR_EMBEDDER_PORT": str(port),
            "VPR_EMBEDDER_ONNX_CACHE_DIR": str(Path(args.state) / "onnx-cache"),
            "VPR_EMBEDDER_THREADS": str(max(1, (os.cpu_count() or 2) // args.embedders)),
        }
        if registry:
            env["VPR_EMBEDDER_CACHE_REDIS_URL"] = registry
        embedders.append(
            (f"embedder-{index}", f"127.0.0.1:{port}", cluster.start(f"embedder-{index}", "services.embedder", env))
        )
    for name, address, process in embedders:
        wait_serving(address, process, name, args.timeout_s)
    embedder_addresses = ",".join(address for _, address, _ in embedders)
    print(f"embedders ready at {embedder_addresses} ({time.monotonic() - started:.0f}s)", flush=True)

    with RemoteEmbedder(embedder_addresses) as remote:
        api = VPR(store, embedder=remote, progress=True)
        built = build_demo(api, data, panoramas=args.panoramas, queries=args.queries)
    print(f"gallery: {'built ' + ', '.join(built) if built else 'reused'} in {store}", flush=True)

    def start_shard(city: str) -> tuple[str, subprocess.Popen]:
        port = free_port()
        env = {
            "VPR_SHARD_PORT": str(port),
            "VPR_SHARD_STORE_ROOT": str(store),
            "VPR_SHARD_CITY": city,
        }
        if registry:
            env.update({"VPR_SHARD_REGISTRY_REDIS_URL": registry, "VPR_SHARD_REGISTRY_PREFIX": registry_prefix})
        return f"127.0.0.1:{port}", cluster.start(f"shard-{city}", "services.shard", env)

    cities = api.store.cities()
    shards = [(city, *start_shard(city)) for city in cities]
    for city, address, process in shards:
        wait_serving(address, process, f"shard {city}", args.timeout_s)
    shards_file = Path(args.state) / "shards.json"
    shards_file.write_text(json.dumps({"shards": [{"city": c, "addresses": [a]} for c, a, _ in shards]}, indent=2))
    router_port = free_port()
    env = {"VPR_ROUTER_PORT": str(router_port), "VPR_ROUTER_SHARDS_FILE": str(shards_file)}
    cache = "in-process cache"
    if registry:
        env.update(
            {
                "VPR_ROUTER_CACHE_REDIS_URL": registry,
                "VPR_ROUTER_REGISTRY_REDIS_URL": registry,
                "VPR_ROUTER_REGISTRY_PREFIX": registry_prefix,
            }
        )
        cache = f"Redis cache and shard registry at {registry}"
    router = cluster.start("router", "services.router", env)
    router_address = f"127.0.0.1:{router_port}"
    wait_serving(router_address, router, "router", args.timeout_s)

    # The demo's accounts are fresh on every start; the password is printed here, never logged.
    gateway_state = Path(args.state) / "gateway"
    gateway_state.mkdir(parents=True, exist_ok=True)
    (gateway_state / "gateway.db").unlink(missing_ok=True)
    password = secrets.token_urlsafe(12)
    gateway_port = args.gateway_port or free_port()
    env = {
        "VPR_GATEWAY_PORT": str(gateway_port),
        "VPR_GATEWAY_EMBEDDER_ADDR": embedder_addresses,
        "VPR_GATEWAY_ROUTER_ADDR": router_address,
        "VPR_GATEWAY_STORE_ROOT": str(store),
        "VPR_GATEWAY_DATABASE_URL": f"sqlite:///{(gateway_state / 'gateway.db').resolve()}",
        "VPR_GATEWAY_STORAGE_DIR": str(gateway_state),
        "VPR_GATEWAY_ADMIN_USERNAME": "admin",
        "VPR_GATEWAY_DEMO_DATA_DIR": str(data),
        "VPR_GATEWAY_ADMIN_PASSWORD": password,
    }
    gateway = cluster.start("gateway", "services.gateway", env)
    gateway_url = f"http://127.0.0.1:{gateway_port}"
    wait_http_ready(f"{gateway_url}/readyz", gateway, "gateway", args.timeout_s)
    if cluster.metrics:
        cluster.metrics_urls["gateway"] = f"{gateway_url}/metrics"  # without a token: loopback clients only
    user_id, key = demo_api_key(gateway_url, "admin", password)
    print(
        f"\ncluster up in {time.monotonic() - started:.0f}s: {len(embedders)} embedders, "
        f"shards {', '.join(cities)}, router at {router_address} ({cache}), gateway at {gateway_url}; "
        f"logs in {cluster.logs}"
    )
    return Started(
        cities,
        embedder_addresses,
        router_address,
        gateway_url,
        password,
        user_id,
        key,
        lambda city: start_shard(city)[0],
        registry,
    )


def launch(args) -> None:
    # Ctrl-C and SIGTERM both stop everything cleanly, even when started from a script that ignores SIGINT.
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    cluster = Cluster(Path(args.state) / "logs", env={CONFIG_ENV: str(Path(args.config).resolve())})
    cluster.metrics = args.metrics
    try:
        up = start(args, cluster)
        # a demo query photo (cities built later, e.g. by `vpr eval`, have none under the demo data)
        data = Path(args.data)
        example = next((p for city in up.cities for p in sorted((data / city / "queries").glob("*.jpg"))), "photo.jpg")
        print(
            f"web page: {up.gateway}/   login: admin / {up.password}   API key (user id {up.user_id}): {up.key}   "
            f"docs: {up.gateway}/docs"
        )
        print(f"search it:  .venv/bin/vpr --embedder {up.embedders} --router {up.router} search {example}")
        print(
            f"or:  curl -H 'X-API-Key: {up.key}' -F files=@{example} -F num_preds_per_query=5 "
            f"{up.gateway}/api/v1/search"
        )
        if cluster.metrics:
            print("metrics: " + ", ".join(f"{name} {url}" for name, url in cluster.metrics_urls.items()))
        print("Ctrl-C stops everything.", flush=True)
        if args.exit_when_ready:
            return
        served = set(up.cities)
        store = GalleryStore(args.store)
        while True:
            time.sleep(0.5)
            cluster.supervise()
            for city in sorted(set(store.cities()) - served) if up.registry else ():
                served.add(city)
                print(f"new city {city} in the store: shard at {up.add_shard(city)}", flush=True)
    except KeyboardInterrupt:
        print("\nstopping the cluster", file=sys.stderr)
    finally:
        cluster.stop()


def arguments() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="var/gallery", help="gallery store (reused when present)")
    parser.add_argument("--data", default="var/demo-data", help="synthetic demo data")
    parser.add_argument("--state", default="var/cluster", help="logs, ONNX cache, shard registry file")
    parser.add_argument(
        "--config",
        default=os.environ.get(CONFIG_ENV) or str(CONFIG),
        help="configuration file every tier reads (default $VPR_CONFIG, else deploy/vpr.toml)",
    )
    parser.add_argument("--embedders", type=int, default=2)
    parser.add_argument("--panoramas", type=int, default=100, help="panoramas per demo city")
    parser.add_argument("--queries", type=int, default=60, help="query photos per demo city")
    parser.add_argument("--redis-url", default="redis://127.0.0.1:6379/1")
    parser.add_argument("--gateway-port", type=int, default=0, help="HTTP port of the gateway (0: a free one)")
    parser.add_argument("--timeout-s", type=float, default=300.0, help="longest wait for a tier to be SERVING")
    parser.add_argument("--exit-when-ready", action="store_true", help="stop the cluster once it is up (for tests)")
    parser.add_argument("--metrics", action="store_true", help="every tier serves Prometheus /metrics (printed)")
    return parser


def main(argv=None) -> None:
    parser = arguments()
    args = parser.parse_args(argv)
    # A file that is missing, no TOML or has an unknown section would stop every tier: say so once, up front.
    # (Each tier checks the keys of its own sections as it starts, and its log names a bad one.)
    if problems := ConfigFile.read(args.config).problems:
        parser.error("\n  ".join(problems))
    launch(args)


if __name__ == "__main__":
    main()
