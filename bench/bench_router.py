"""Router overhead and cache effect, against one shard called directly (the baseline, same run).

    .venv/bin/python bench/bench_router.py [--items 20000] [--dim 1280] [--batch 5] [--k 10] [--rounds 300]

Starts, as separate processes on this machine: one shard over a synthetic city (random unit
descriptors, the default model's dimension), a router without cache, and a router with a
private Redis cache. Requests alternate between the paths so drift hits them alike. Prints a
table and writes var/bench/bench_router.json. Goal: router p50 ≤ 1.15 × direct shard p50.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.support.cluster import (  # noqa: E402
    PrivateRedis,
    free_port,
    health_status,
    publish,
    random_city,
    router_request,
    shard_process,
    unit_rows,
    wait_until,
)
from vpr.cluster.clients import RouterClient, ShardClient  # noqa: E402
from vpr.gallery.store import GalleryStore  # noqa: E402
from vpr.v1 import shard_pb2  # noqa: E402
from vpr.wire import descriptors_to_proto  # noqa: E402

MODEL_ID = "bench-model"


def start_router(shards_file: Path, **env) -> tuple[subprocess.Popen, str]:
    port = free_port()
    variables = {
        **os.environ,
        "VPR_ROUTER_SHARDS_FILE": str(shards_file),
        "VPR_ROUTER_PORT": str(port),
        "VPR_ROUTER_LOG_LEVEL": "WARNING",
        **{f"VPR_ROUTER_{k.upper()}": str(v) for k, v in env.items()},
    }
    process = subprocess.Popen(
        [sys.executable, "-m", "services.router"], cwd=ROOT, env=variables, stdout=subprocess.DEVNULL
    )
    address = f"127.0.0.1:{port}"
    wait_until(lambda: process.poll() is not None or health_status(address) == 1, 30, what="router")
    return process, address


def percentile_ms(samples: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples) * 1000, q))


async def measure(args, shard_address: str, plain_router: str, cached_router: str) -> dict:
    rng = np.random.default_rng(1)
    shard = ShardClient(shard_address, timeout_s=10)
    router = RouterClient(plain_router, timeout_s=10)
    cached = RouterClient(cached_router, timeout_s=10)
    timings: dict[str, list[float]] = {
        "shard direct": [],
        "router (no cache)": [],
        "router cache miss": [],
        "router cache hit": [],
    }
    repeated = router_request(unit_rows(rng, args.batch, args.dim), args.k, model_id=MODEL_ID)

    async def timed(name, call):
        started = time.perf_counter()
        response = await call
        timings[name].append(time.perf_counter() - started)
        return response

    await cached.search(repeated)  # the entry the hits will read
    for round_number in range(args.rounds + 10):
        queries = unit_rows(rng, args.batch, args.dim)
        shard_request = shard_pb2.ShardSearchRequest(
            queries=descriptors_to_proto(queries, MODEL_ID), k=args.k, precision=5
        )
        calls = [
            ("shard direct", lambda: shard.search(shard_request)),
            ("router (no cache)", lambda: router.search(router_request(queries, args.k, model_id=MODEL_ID))),
            ("router cache miss", lambda: cached.search(router_request(queries + 1e-3, args.k, model_id=MODEL_ID))),
            ("router cache hit", lambda: cached.search(repeated)),
        ]
        for name, call in calls[round_number % 4 :] + calls[: round_number % 4]:
            response = await timed(name, call())
            if name == "router cache hit":
                assert response.cached
            elif name.startswith("router"):
                assert not response.cached and not response.coverage.failed
    for series in timings.values():
        del series[:10]  # warm-up
    for client in (shard, router, cached):
        await client.close()
    return timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--items", type=int, default=20000)
    parser.add_argument("--dim", type=int, default=1280)
    parser.add_argument("--batch", type=int, default=5, help="descriptors per request (one image's crops)")
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=300)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        store = GalleryStore(folder / "store")
        rng = np.random.default_rng(0)
        _, lat, lng = random_city(rng, "turin", args.items)
        publish(store, "turin", unit_rows(rng, args.items, args.dim), lat, lng, model_id=MODEL_ID)
        shard = shard_process(store.root, "turin", watch_interval_s=0).start()
        shards_file = folder / "shards.json"
        shards_file.write_text(json.dumps({"shards": [{"city": "turin", "addresses": [shard.address]}]}))
        redis = PrivateRedis(folder).start()
        processes = []
        try:
            plain, plain_address = start_router(shards_file, cache_memory_entries=0, hedge_enabled="false")
            cached, cached_address = start_router(shards_file, cache_redis_url=redis.url, hedge_enabled="false")
            processes = [plain, cached]
            timings = asyncio.run(measure(args, shard.address, plain_address, cached_address))
        finally:
            for process in processes:
                process.terminate()
                process.wait(10)
            shard.stop()
            redis.stop()

    base = statistics.median(timings["shard direct"])
    rows = []
    print(
        f"\n{args.items} items × {args.dim}-d flat index, {args.batch} descriptors/request, k={args.k}, "
        f"{args.rounds} requests per path, sequential, one client\n"
    )
    print(f"{'path':<22}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'× shard p50':>13}")
    for name, samples in timings.items():
        p50 = statistics.median(samples)
        row = {
            "path": name,
            "p50_ms": p50 * 1000,
            "p90_ms": percentile_ms(samples, 90),
            "p99_ms": percentile_ms(samples, 99),
            "ratio_to_shard_p50": p50 / base,
        }
        rows.append(row)
        print(
            f"{name:<22}{row['p50_ms']:>9.2f}{row['p90_ms']:>9.2f}{row['p99_ms']:>9.2f}{row['ratio_to_shard_p50']:>13.3f}"
        )
    ratio = rows[1]["ratio_to_shard_p50"]
    hit_vs_miss = rows[3]["p50_ms"] / rows[2]["p50_ms"]
    print(
        f"\nrouter/shard p50 ratio {ratio:.3f} (goal ≤ 1.15: {'met' if ratio <= 1.15 else 'NOT met'}); "
        f"cache hit p50 is {hit_vs_miss:.3f}× a miss"
    )
    out = ROOT / "var" / "bench"
    out.mkdir(parents=True, exist_ok=True)
    report = {
        "benchmark": "router",
        "settings": vars(args),
        "rows": rows,
        "router_over_shard_p50": ratio,
        "cache_hit_over_miss_p50": hit_vs_miss,
        "goal_router_over_shard_p50": 1.15,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    (out / "bench_router.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out / 'bench_router.json'}")


if __name__ == "__main__":
    main()
