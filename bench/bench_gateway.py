"""End to end through the gateway (issue 12, item 5): /api/v1/search over three cities of N crops each, at
1 and 8 concurrent clients, a cache miss beside a hit, and where the time goes, read from every
tier's own Prometheus metrics.

    .venv/bin/python bench/bench_gateway.py [--crops 100000] [--requests 40] [--state var/bench/gateway]

The cluster is the launcher's (services.launch.start, every tier with its /metrics) on its demo gallery,
rendered and embedded once under --state and reused by a later run. Each demo city is then published
again as "<city>-big" of --crops crops: its own crops plus distractors from bench/distractors.py's
generator fitted on the demo gallery's crops, straight into the store (nothing embedded; the index type
follows the store's threshold, as a builder's would). Searches ask the three big cities only.

Queries are the demo's query photos. A miss sends a photo the cluster has not seen (each request cuts a
strip of its own width off the right edge and colours a corner pixel by the run, so its descriptor is
new); a hit sends again the bytes that the miss at the same concurrency sent, which the embedders answer
from their descriptor cache and the router from its answer cache (both Redis when it answers, as the
launcher sets up); the table counts each cache's hits.
Re-ranking is off: distractors have no images to verify. The baseline is the miss at one client.

Prints a table, writes <state>/bench_gateway.json and a PNG of the time per tier.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import itertools
import json
import os
import sys
import time
from pathlib import Path

import httpx
import numpy as np
from PIL import Image
from prometheus_client.parser import text_string_to_metric_families

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_router import percentile_ms  # noqa: E402
from distractors import CHUNK_ROWS, DistractorGenerator  # noqa: E402

from services import launch  # noqa: E402
from vpr.datasets import read_manifest  # noqa: E402
from vpr.gallery.index import AUTO, index_type_for  # noqa: E402
from vpr.gallery.store import GalleryStore  # noqa: E402
from vpr.geo import offset_to_lat_lng  # noqa: E402

DEMO_CITIES = ("turin", "milan", "rome")
SPREAD_M = 5000.0  # distractors lie within this of their city's centre
PHASES = (("miss", 1), ("miss", 8), ("hit", 1), ("hit", 8))


def big(city: str) -> str:
    return f"{city}-big"


def big_city_items(version, city: str, crops: int, rng):
    """The items of `city`'s big copy chunk by chunk: the demo city's crops, then distractors around them."""
    demo = version.items.items_at(np.arange(len(version.items)))
    yield [{**item, "city": big(city), "thumb": None} for item in demo]
    lat0, lng0 = float(np.mean(version.lat)), float(np.mean(version.lng))
    distractors = crops - len(demo)
    for start in range(0, distractors, CHUNK_ROWS):
        east, north = rng.uniform(-SPREAD_M, SPREAD_M, (2, min(CHUNK_ROWS, distractors - start)))
        lat, lng = offset_to_lat_lng(lat0, lng0, east, north)
        items = []
        for offset, (a, b) in enumerate(zip(lat, lng)):
            n = start + offset
            items.append(
                {"key": f"d{n}", "path": f"distractor/{n}.jpg", "lat": float(a), "lng": float(b), "city": big(city)}
                | {"pano_id": f"d{n // 7}", "crop_index": n % 7, "heading": (n % 7) * 360.0 / 7}
            )
        yield items


def big_city_descriptors(version, crops: int, generator: DistractorGenerator):
    """The descriptors of big_city_items' chunks, chunk for chunk."""
    positions = np.arange(len(version.items))
    yield version.descriptors(positions)
    distractors = crops - len(positions)
    for number, start in enumerate(range(0, distractors, CHUNK_ROWS)):
        yield generator.chunk(number, min(CHUNK_ROWS, distractors - start))


def publish_big_cities(store: GalleryStore, crops: int) -> list[str]:
    """The big cities published unless the store holds them at `crops` already; returns those published."""

    def built(city: str) -> bool:
        if not store.current_version(big(city)):
            return False
        manifest = store.manifest(big(city))
        return manifest["count"] == crops and manifest["index_type"] == index_type_for(
            AUTO, crops, store.approximate_from
        )

    if all(built(city) for city in DEMO_CITIES):
        return []
    demo = {city: store.open(city) for city in DEMO_CITIES}
    fit = np.concatenate([v.descriptors(np.arange(len(v.items))) for v in demo.values()])
    generator = DistractorGenerator.fit(fit, rank=min(128, len(fit) - 1))
    published = []
    for seed, (city, version) in enumerate(demo.items()):
        if built(city):
            continue
        started = time.monotonic()
        # two independent streams, which publish() asks in turn: itertools.tee between them would keep up to
        # 57 chunks alive (CPython frees its buffer 57 values at a time)
        items = big_city_items(version, city, crops, np.random.default_rng(seed))
        store.publish(big(city), items, big_city_descriptors(version, crops, generator), version.model_id, AUTO)
        index_type = store.manifest(big(city))["index_type"]
        print(f"published {big(city)}: {crops} crops, {index_type}, in {time.monotonic() - started:.0f}s", flush=True)
        published.append(big(city))
    return published


def query_photos(data: Path) -> list[bytes]:
    return [Path(r.path).read_bytes() for city in DEMO_CITIES for r in read_manifest(data / city / "queries.csv", city)]


def fresh_photo(photo: bytes, number: int, salt: int) -> bytes:
    """`photo` with a strip of its own width cut off its right edge and a corner pixel of this run's colour:
    a descriptor that no request had, in this run (`number`) or an earlier one (`salt`), whose answers the
    router's cache (Redis, kept between runs) still holds."""
    image = Image.open(io.BytesIO(photo)).convert("RGB")
    image = image.crop((0, 0, image.width - 1 - number % (image.width // 4), image.height))
    image.putpixel((0, 0), (salt & 255, salt >> 8 & 255, salt >> 16 & 255))
    out = io.BytesIO()
    image.save(out, "JPEG", quality=92)
    return out.getvalue()


def scrape(urls: dict[str, str]) -> dict[tuple[str, frozenset], float]:
    """Every sample of every tier, summed over the processes that share a name and labels."""
    totals: dict[tuple[str, frozenset], float] = {}
    for url in urls.values():
        for family in text_string_to_metric_families(httpx.get(url, timeout=10).text):
            for sample in family.samples:
                key = (sample.name, frozenset(sample.labels.items()))
                totals[key] = totals.get(key, 0.0) + sample.value
    return totals


def summed(delta: dict, name: str, **labels: str) -> float:
    wanted = set(labels.items())
    return sum(value for (sample, found), value in delta.items() if sample == name and wanted <= found)


def tier_times_ms(delta: dict, requests: int, shards: int) -> dict[str, float]:
    """Mean milliseconds per search spent in each tier, from the phase's metric deltas.

    The gateway times its waits on the embedder and the router; each gRPC tier times its handler, the
    embedder its forward passes (shared by the requests of one batch) and each shard its faiss search.
    The shards run in parallel, so theirs is the mean over the cities."""

    def per_request(seconds: float, share: int = 1) -> float:
        return 1000 * seconds / requests / share

    total = per_request(summed(delta, "vpr_gateway_request_latency_seconds_sum", route="/api/v1/search"))
    embed_wait = per_request(summed(delta, "vpr_gateway_tier_latency_seconds_sum", tier="embedder"))
    route_wait = per_request(summed(delta, "vpr_gateway_tier_latency_seconds_sum", tier="router"))
    inference = per_request(summed(delta, "vpr_embedder_inference_seconds_sum"))
    shard = per_request(summed(delta, "vpr_rpc_latency_seconds_sum", tier="shard", method="Search"), shards)
    search = per_request(summed(delta, "vpr_shard_search_seconds_sum"), shards)
    return {
        "gateway own (upload, auth, save, respond)": total - embed_wait - route_wait,
        "embedder: decode, queue, transfer": embed_wait - inference,
        "embedder: forward passes": inference,
        "router: cache, fan-out, merge": route_wait - shard,
        "shard: request, filter, hits": shard - search,
        "shard: faiss search": search,
        "total": total,
    }


async def run_phase(gateway: str, key: str, photos: list[bytes], cities: str, concurrency: int) -> dict:
    limit = asyncio.Semaphore(concurrency)
    latencies: list[float] = []
    failed = 0

    async def one(client: httpx.AsyncClient, photo: bytes) -> None:
        nonlocal failed
        async with limit:
            started = time.perf_counter()
            response = await client.post(
                "/api/v1/search",
                headers={"X-API-Key": key},
                files={"files": ("query.jpg", photo, "image/jpeg")},
                data={"num_preds_per_query": "5", "cities": cities},
            )
            latencies.append(time.perf_counter() - started)
            if response.status_code != 200 or response.json()["results"][0]["coverage"]["failed"]:
                failed += 1

    started = time.perf_counter()
    async with httpx.AsyncClient(base_url=gateway, timeout=120) as client:
        await asyncio.gather(*(one(client, photo) for photo in photos))
    wall = time.perf_counter() - started
    return {
        "requests": len(photos),
        "failed": failed,
        "p50_ms": percentile_ms(latencies, 50),
        "p99_ms": percentile_ms(latencies, 99),
        "per_s": len(photos) / wall,
    }


def wait_for_cities(gateway: str, key: str, crops: int, timeout_s: float = 600) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        listed = httpx.get(
            f"{gateway}/api/v1/cities", params={"pois": "false"}, headers={"X-API-Key": key}, timeout=60
        ).json()
        counts = {
            c["city"]: c["count"] for c in listed["cities"] if c["shards"] and all(s["healthy"] for s in c["shards"])
        }
        if all(counts.get(big(city)) == crops for city in DEMO_CITIES):
            return
        time.sleep(2)
    raise SystemExit(f"the big cities were not served within {timeout_s:g}s")


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phases = report["phases"]
    names = [n for n in phases[0]["tiers_ms"] if n != "total"]
    figure, axes = plt.subplots(figsize=(9, 4))
    left = np.zeros(len(phases))
    for name in names:
        values = np.array([max(0.0, p["tiers_ms"][name]) for p in phases])
        axes.barh([f"{p['cache']} ×{p['concurrency']}" for p in phases], values, left=left, label=name)
        left += values
    axes.set_xlabel("ms per search")
    axes.set_title(f"gateway end to end, 3 cities × {report['crops']} crops ({report['date']})")
    axes.legend(fontsize=7, loc="lower right")
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--crops", type=int, default=100_000, help="crops per city")
    parser.add_argument("--requests", type=int, default=40, help="searches per phase")
    parser.add_argument("--state", type=Path, default=Path("var/bench/gateway"))
    args = parser.parse_args()
    os.environ["VPR_SHARD_RERANK_PREPARE"] = "false"  # distractors have no images to extract features from
    state = args.state.resolve()
    launcher = launch.arguments().parse_args(
        ["--store", str(state / "store"), "--data", str(state / "demo-data"), "--state", str(state / "cluster")]
    )
    cluster = launch.Cluster(state / "cluster" / "logs", env={launch.CONFIG_ENV: str(launch.CONFIG)}, metrics=True)
    try:
        up = launch.start(launcher, cluster)
        if publish_big_cities(GalleryStore(launcher.store), args.crops):
            # the launcher starts one shard per city of the store: start again to serve the new ones
            cluster.stop()
            cluster = launch.Cluster(cluster.logs, env=cluster.env, metrics=True)
            up = launch.start(launcher, cluster)
        wait_for_cities(up.gateway, up.key, args.crops)
        cities = ",".join(big(city) for city in DEMO_CITIES)
        photos = query_photos(Path(launcher.data))
        strips, salt = itertools.count(), int.from_bytes(os.urandom(3), "big")  # a fresh photo's strip and colour
        warm = [fresh_photo(p, next(strips), salt) for p in photos[:8]]
        asyncio.run(run_phase(up.gateway, up.key, warm, cities, 2))  # ONNX sessions, page cache, connections
        sent: dict[int, list[bytes]] = {}
        phases = []
        for cache, concurrency in PHASES:
            if cache == "miss":
                batch = [fresh_photo(photos[i % len(photos)], next(strips), salt) for i in range(args.requests)]
                sent[concurrency] = batch
            else:
                batch = sent[concurrency]
            before = scrape(cluster.metrics_urls)
            measured = asyncio.run(run_phase(up.gateway, up.key, batch, cities, concurrency))
            after = scrape(cluster.metrics_urls)
            delta = {k: v - before.get(k, 0.0) for k, v in after.items()}
            measured |= {
                "cache": cache,
                "concurrency": concurrency,
                "router_cache_hits": summed(delta, "vpr_router_cache_hits_total"),
                "embedder_cache_hits": summed(delta, "vpr_embedder_cache_hits_total"),
            }
            measured["tiers_ms"] = tier_times_ms(delta, args.requests, len(DEMO_CITIES))
            phases.append(measured)
            print(f"{cache} ×{concurrency}: p50 {measured['p50_ms']:.0f} ms, {measured['per_s']:.2f}/s", flush=True)
    finally:
        cluster.stop()
    report = {"date": time.strftime("%Y-%m-%d"), "crops": args.crops, "cpus": os.cpu_count(), "phases": phases}
    (state / "bench_gateway.json").write_text(json.dumps(report, indent=1))
    plot(report, state / "bench_gateway.png")
    base = phases[0]
    print(f"\n3 cities × {args.crops} crops, {args.requests} searches per phase; baseline: miss ×1")
    print(
        f"{'cache':6} {'clients':>7} {'failed':>6} {'router hits':>11} {'embedder hits':>13} {'p50_ms':>8} {'p99_ms':>8} {'per_s':>6} {'p50/base':>8}"
    )
    for p in phases:
        print(
            f"{p['cache']:6} {p['concurrency']:7d} {p['failed']:6d} {p['router_cache_hits']:11.0f} "
            f"{p['embedder_cache_hits']:13.0f} {p['p50_ms']:8.1f} "
            f"{p['p99_ms']:8.1f} {p['per_s']:6.2f} {p['p50_ms'] / base['p50_ms']:8.2f}"
        )
    print("\nms per search in each tier (share of the gateway's total)")
    names = list(base["tiers_ms"])
    print(f"{'tier':42}" + "".join(f"{p['cache'] + ' ×' + str(p['concurrency']):>16}" for p in phases))
    for name in names:
        cells = "".join(
            f"{p['tiers_ms'][name]:9.1f} ({p['tiers_ms'][name] / p['tiers_ms']['total']:4.0%})" for p in phases
        )
        print(f"{name:42}{cells}")
    print(f"\nwrote {state / 'bench_gateway.json'} and {state / 'bench_gateway.png'}")


if __name__ == "__main__":
    main()
