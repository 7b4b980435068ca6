"""Embedder service benchmark: what the gRPC tier costs, and what the ONNX Runtime backend buys.

    .venv/bin/python bench/bench_embedder.py                  # (a) + (b), default settings
    .venv/bin/python bench/bench_embedder.py --sweep          # + batch 1/4/8 × threads 1/2 per backend

(a) service images/s with 8 concurrent clients (one JPEG per request, async EmbedderClient) against a
    raw loop in this process doing decode_image + prepare + forward on the same JPEG bytes with the
    same backend, threads and input size, in batches of max_batch. Goal: ratio ≥ 0.85.
(b) ONNX Runtime vs eager torch images/s on prepared 320×180 batches. Goal: ≥ 2×.

The service runs as a subprocess (python -m services.embedder), as deployed. Measurements alternate
(raw, service, raw, service, ...) and the best round of each counts, so a neighbour's burst of CPU
use on a shared machine hits both sides alike. Prints a table, writes var/bench/embedder-<time>.json.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.embedder.backends import build_backend  # noqa: E402
from services.embedder.config import EmbedderSettings  # noqa: E402
from services.settings import load_settings  # noqa: E402
from vpr.cluster.clients import EmbedderClient  # noqa: E402
from vpr.images import decode_image, resize_long_side  # noqa: E402
from vpr.models import load_model  # noqa: E402


def street_like_jpegs(count: int, height: int = 360, width: int = 640) -> list[bytes]:
    """Distinct structured 16:9 JPEGs (prepared to 320×180 at the default input size)."""
    out = []
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    for seed in range(count):
        rng = np.random.default_rng(seed)
        image = np.stack(
            [
                127 + 100 * np.sin(xs / rng.uniform(4, 50) + ys / rng.uniform(4, 50) + rng.uniform(0, 6))
                for _ in range(3)
            ],
            axis=-1,
        )
        image[int(rng.uniform(0, height / 2)) :, : int(rng.uniform(0, width))] *= 0.5
        buffer = io.BytesIO()
        Image.fromarray(np.clip(image, 0, 255).astype(np.uint8)).save(buffer, "JPEG", quality=90)
        out.append(buffer.getvalue())
    return out


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


# -- (a) raw loop vs service ------------------------------------------------------------------------
def raw_images_per_s(backend, prepare, jpegs: list[bytes], batch: int) -> float:
    started = time.perf_counter()
    for start in range(0, len(jpegs), batch):
        pixels = [prepare(decode_image(data).pixels) for data in jpegs[start : start + batch]]
        backend.run(np.stack(pixels))
    return len(jpegs) / (time.perf_counter() - started)


async def service_images_per_s(address: str, jpegs: list[bytes], clients: int) -> float:
    async with EmbedderClient(address, timeout_s=60) as client:
        await client.embed(jpegs[:1])  # connect
        queue = list(range(len(jpegs)))

        async def worker():
            while queue:
                index = queue.pop()
                await client.embed([jpegs[index]], names=[f"bench{index}.jpg"])

        started = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(clients)))
        return len(jpegs) / (time.perf_counter() - started)


def start_service(env: dict) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, **env, "VPR_EMBEDDER_PORT": str(port), "VPR_EMBEDDER_LOG_LEVEL": "WARNING"}
    process = subprocess.Popen([sys.executable, "-m", "services.embedder"], cwd=ROOT, env=env)
    address = f"127.0.0.1:{port}"
    with grpc.insecure_channel(address) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            if process.poll() is not None:
                raise SystemExit(f"embedder exited with {process.returncode}")
            try:
                if (
                    stub.Check(health_pb2.HealthCheckRequest(service="vpr.v1.Embedder"), timeout=1).status
                    == health_pb2.HealthCheckResponse.SERVING
                ):
                    return process, address
            except grpc.RpcError:
                pass
            time.sleep(0.2)
    process.kill()
    raise SystemExit("embedder did not become SERVING within 300 s")


def bench_service(args, settings, jpegs) -> dict:
    model = load_model(settings.model_name, input_long_side=args.long_side)
    backend, _ = build_backend(settings.engine, model, threads=settings.threads, onnx_cache_dir=settings.onnx_cache_dir)

    def prepare(pixels):
        return resize_long_side(pixels, model.input_long_side)

    env = {
        "VPR_ENGINE": settings.engine,
        "VPR_EMBEDDER_THREADS": str(settings.threads),
        "VPR_EMBEDDER_MAX_BATCH": str(settings.max_batch),
        "VPR_EMBEDDER_MAX_WAIT_MS": str(settings.max_wait_ms),
        "VPR_INPUT_LONG_SIDE": str(args.long_side),
        "VPR_LONG_SIDES": "",  # one scale, as the raw loop it is compared with (the default is 320+512)
        "VPR_EMBEDDER_ONNX_CACHE_DIR": str(settings.onnx_cache_dir),
    }
    process, address = start_service(env)
    raw, raw_single, service = [], [], []
    try:
        raw_images_per_s(backend, prepare, jpegs[: settings.max_batch * 2], settings.max_batch)  # warm up
        asyncio.run(service_images_per_s(address, jpegs[:16], args.clients))
        for _ in range(args.rounds):
            raw.append(raw_images_per_s(backend, prepare, jpegs, settings.max_batch))
            raw_single.append(raw_images_per_s(backend, prepare, jpegs[: len(jpegs) // 2], 1))
            service.append(asyncio.run(service_images_per_s(address, jpegs, args.clients)))
    finally:
        process.terminate()
        process.wait(30)
    return {
        "backend": settings.engine,
        "threads": settings.threads,
        "max_batch": settings.max_batch,
        "max_wait_ms": settings.max_wait_ms,
        "clients": args.clients,
        "images": len(jpegs),
        "raw_batched_img_s": raw,
        "raw_batch1_img_s": raw_single,
        "service_img_s": service,
        "ratio_best": max(service) / max(raw),
        "ratio_median": statistics.median(service) / statistics.median(raw),
        "ratio_vs_best_raw": max(service) / max(raw + raw_single),
    }


# -- (b) backends, and the batch-size sweep ------------------------------------------------------------
def backend_rates(model, settings, threads: int, batches: tuple[int, ...], rounds: int, height: int, width: int):
    """{(backend, batch): [img/s per round]}, rounds interleaved over backends and batch sizes."""
    rng = np.random.default_rng(0)
    backends = {
        name: build_backend(name, model, threads=threads, onnx_cache_dir=settings.onnx_cache_dir)[0]
        for name in ("torch", "onnxruntime")
    }
    inputs = {b: rng.integers(0, 256, (b, height, width, 3), dtype=np.uint8) for b in batches}
    rates = {(name, b): [] for name in backends for b in batches}
    for backend in backends.values():
        for b in batches:
            backend.run(inputs[b])
    for _ in range(rounds):
        for name, backend in backends.items():
            for b in batches:
                repeats = max(1, 8 // b)
                started = time.perf_counter()
                for _ in range(repeats):
                    backend.run(inputs[b])
                rates[name, b].append(repeats * b / (time.perf_counter() - started))
    return rates


def service_sweep(args) -> None:
    jpegs = street_like_jpegs(args.images)
    rows = []
    print(f"service images/s, {args.clients} clients, best of {args.rounds} rounds (raw batched loop alongside)")
    print(f"{'backend':>11} {'threads':>7} {'max_batch':>9} {'wait ms':>7} {'raw':>7} {'service':>8} {'ratio':>6}")
    for threads in (1, 2):
        for max_batch in (1, 4, 8):
            settings = load_settings(
                EmbedderSettings,
                **({"engine": args.backend} if args.backend else {}),
                threads=threads,
                max_batch=max_batch,
            )
            row = bench_service(args, settings, jpegs)
            rows.append(row)
            print(
                f"{settings.engine:>11} {threads:>7} {max_batch:>9} {settings.max_wait_ms:>7} "
                f"{max(row['raw_batched_img_s']):>7.1f} {max(row['service_img_s']):>8.1f} {row['ratio_best']:>6.2f}",
                flush=True,
            )
    out = ROOT / "var" / "bench" / f"embedder-service-sweep-{time.strftime('%Y%m%d-%H%M%S')}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"load_avg_at_end": os.getloadavg(), "rows": rows}, indent=2))
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", default=None, help="service backend for (a); default: the settings default")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--long-side", type=int, default=320)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--images", type=int, default=96)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--sweep", action="store_true", help="batch 1/4/8 × threads 1/2 for both backends")
    parser.add_argument(
        "--service-sweep", action="store_true", help="(a) only, for the service at threads 1/2 × max_batch 1/4/8"
    )
    args = parser.parse_args()
    if args.service_sweep:
        return service_sweep(args)
    overrides = {k: v for k, v in (("backend", args.backend), ("threads", args.threads)) if v is not None}
    settings = load_settings(EmbedderSettings, **overrides)
    jpegs = street_like_jpegs(args.images)
    results: dict = {
        "machine": {
            "cpus": os.cpu_count(),
            "affinity": len(os.sched_getaffinity(0)),
            "load_avg_at_start": os.getloadavg(),
            "python": platform.python_version(),
        }
    }

    print(
        f"(a) service vs raw loop — backend {settings.engine}, {settings.threads} threads, "
        f"long side {args.long_side}, max_batch {settings.max_batch}, {args.clients} clients"
    )
    service = bench_service(args, settings, jpegs)
    results["service_vs_raw"] = service
    print(f"{'round':>6} {'raw batched':>12} {'raw batch 1':>12} {'service':>9}  img/s")
    for i, (r, r1, s) in enumerate(
        zip(service["raw_batched_img_s"], service["raw_batch1_img_s"], service["service_img_s"])
    ):
        print(f"{i:>6} {r:>12.1f} {r1:>12.1f} {s:>9.1f}")
    print(
        f"service / raw batched: best {service['ratio_best']:.2f}, median {service['ratio_median']:.2f}; "
        f"service / best raw of either: {service['ratio_vs_best_raw']:.2f} (goal ≥ 0.85)\n"
    )

    model = load_model(settings.model_name, input_long_side=args.long_side)
    height, width = model.target_size(360, 640)
    thread_counts = (1, 2) if args.sweep else (settings.threads,)
    batches = (1, 4, 8) if args.sweep else (1, settings.max_batch)
    results["backends"] = []
    print(f"(b) backends at {width}×{height}, img/s best (median) of {args.rounds * 2} interleaved rounds")
    print(f"{'threads':>7} {'batch':>5} {'torch':>16} {'onnxruntime':>16} {'ratio':>6}")
    for threads in thread_counts:
        rates = backend_rates(model, settings, threads, batches, args.rounds * 2, height, width)
        for b in batches:
            torch_rates, ort_rates = rates["torch", b], rates["onnxruntime", b]
            row = {
                "threads": threads,
                "batch": b,
                "torch_img_s": torch_rates,
                "onnxruntime_img_s": ort_rates,
                "ratio_best": max(ort_rates) / max(torch_rates),
            }
            results["backends"].append(row)
            print(
                f"{threads:>7} {b:>5} {max(torch_rates):>7.1f} ({statistics.median(torch_rates):>6.1f}) "
                f"{max(ort_rates):>7.1f} ({statistics.median(ort_rates):>6.1f}) {row['ratio_best']:>6.2f}"
            )
    results["machine"]["load_avg_at_end"] = os.getloadavg()
    out = ROOT / "var" / "bench" / f"embedder-{time.strftime('%Y%m%d-%H%M%S')}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(
        f"\nwrote {out}  (load average {results['machine']['load_avg_at_start'][0]:.1f} at start, "
        f"{results['machine']['load_avg_at_end'][0]:.1f} at end)"
    )


if __name__ == "__main__":
    main()
