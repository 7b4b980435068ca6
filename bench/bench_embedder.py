"""Embedder benchmark: the descriptor as served, what the gRPC tier costs, what ONNX Runtime buys, and
whether a faster ONNX Runtime path keeps the descriptors.

    .venv/bin/python bench/bench_embedder.py                  # (a) + (b) + (c), the served descriptor
    .venv/bin/python bench/bench_embedder.py --single-scale   # the same at long side 320 alone (the old bench)
    .venv/bin/python bench/bench_embedder.py --skip-candidates / --skip-service
    .venv/bin/python bench/bench_embedder.py --sweep          # + torch vs onnxruntime on prepared batches
    .venv/bin/python bench/bench_embedder.py --service-sweep  # the service at threads 1/2 × max_batch 1/4/8

The descriptor is the one the embedders serve by default (EmbedderSettings, the same as deploy/vpr.toml):
lite0-gem averaged over long sides 320+512, ONNX Runtime, the settings' threads and max_batch.

(a) service images/s at 1, 8 and 32 concurrent clients (one JPEG per request, async EmbedderClient)
    against a raw loop in this process doing decode_image + resize to each long side + forward +
    combine_scales on the same JPEG bytes with the same backend and threads, in batches of max_batch
    (and of 1). Goal: ratio ≥ 0.85.
(b) ONNX Runtime vs eager torch, through the service: a raw loop has no clients, so a second service
    runs with VPR_ENGINE=torch and both are measured at 1, 8 and 32 clients. Goal: ≥ 2×.
(c) faster ONNX Runtime paths against the served one (ORT_ENABLE_ALL on the fp32 export): lower graph
    optimisation levels, and int8 static quantisation (QDQ, calibrated on synthetic training-city
    images, seed 1000, never on Gardens Point). Each is timed in-process on the served multi-scale raw
    loop (the service cannot load a candidate graph), and its descriptors are compared with the served
    ones on Gardens Point images (cosine, mean and minimum). A candidate with minimum cosine ≥ 0.99 that is
    faster gets Gardens Point global R@1 on the three pairs beside the served descriptor
    (bench_gardens_point.run_pair, in a scratch store); it would be worth serving only if R@1 moves by
    ≤ 0.01 on every pair. Nothing here changes what is served.

Services run as subprocesses (python -m services.embedder), as deployed. Measurements alternate (raw,
services at each client count, raw, ...) and the best round of each counts, so a neighbour's burst of CPU
use on a shared machine hits all sides alike. Prints tables, writes var/bench/embedder-<time>.json and a
PNG of images/s by clients beside it.
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import csv
import io
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.embedder.backends import build_backend  # noqa: E402
from services.embedder.config import EmbedderSettings  # noqa: E402
from services.launch import free_port, wait_serving  # noqa: E402
from services.settings import load_settings  # noqa: E402
from vpr.cluster.clients import EmbedderClient  # noqa: E402
from vpr.embedding import Embedder  # noqa: E402
from vpr.forward import OnnxForward  # noqa: E402
from vpr.images import decode_image, resize_long_side  # noqa: E402
from vpr.multiscale import combine_scales, descriptor_model_id  # noqa: E402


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


# -- (a) raw loop vs service, (b) onnxruntime vs torch through the service ----------------------------
def raw_images_per_s(backend, long_sides: tuple[int, ...], jpegs: list[bytes], batch: int) -> float:
    """decode + resize to each long side + one pass per side + combine_scales, `batch` images at a time."""
    started = time.perf_counter()
    for start in range(0, len(jpegs), batch):
        decoded = [decode_image(data).pixels for data in jpegs[start : start + batch]]
        per_scale = [backend.run(np.stack([resize_long_side(p, side) for p in decoded])) for side in long_sides]
        combine_scales(np.stack(per_scale, axis=1))
    return len(jpegs) / (time.perf_counter() - started)


async def service_images_per_s(address: str, jpegs: list[bytes], clients: int) -> float:
    async with EmbedderClient(address, timeout_s=120) as client:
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
    try:
        wait_serving(address, process, "embedder", 300)
    except (RuntimeError, TimeoutError) as error:
        process.kill()
        raise SystemExit(str(error)) from None
    return process, address


def long_sides_of(settings, model) -> tuple[int, ...]:
    return tuple(settings.long_sides) or (model.input_long_side,)


def service_env(settings, engine: str) -> dict:
    return {
        "VPR_MODEL": settings.model_name,
        "VPR_ENGINE": engine,
        "VPR_EMBEDDER_THREADS": str(settings.threads),
        "VPR_EMBEDDER_MAX_BATCH": str(settings.max_batch),
        "VPR_EMBEDDER_MAX_WAIT_MS": str(settings.max_wait_ms),
        "VPR_LONG_SIDES": ",".join(map(str, settings.long_sides)),  # "" = the model's input size alone
        "VPR_EMBEDDER_ONNX_CACHE_DIR": str(settings.onnx_cache_dir),
        "VPR_EMBEDDER_CACHE_MEMORY_ENTRIES": "0",  # every round sends the same photos: embed them, not look them up
        **({"VPR_INPUT_LONG_SIDE": str(settings.input_long_side)} if settings.input_long_side else {}),
    }


def bench_service(args, settings, jpegs, clients: tuple[int, ...], engines: tuple[str, ...]) -> dict:
    """Raw loop (settings.engine, batched and batch 1) and one service per engine at each client count,
    alternating round by round. {"raw_batched_img_s": [...], "raw_batch1_img_s": [...],
    "service_img_s": {engine: {clients: [...]}}} plus the settings."""
    model = settings.descriptor.load_model()
    sides = long_sides_of(settings, model)
    backend, _ = build_backend(settings.engine, model, threads=settings.threads, onnx_cache_dir=settings.onnx_cache_dir)
    services = {}
    raw, raw_single = [], []
    rates: dict[str, dict[int, list[float]]] = {engine: {c: [] for c in clients} for engine in engines}
    try:
        for engine in engines:
            services[engine] = start_service(service_env(settings, engine))
        raw_images_per_s(backend, sides, jpegs[: settings.max_batch * 2], settings.max_batch)  # warm up
        for _, address in services.values():
            asyncio.run(service_images_per_s(address, jpegs[:8], max(clients)))
        for round_ in range(args.rounds):
            raw.append(raw_images_per_s(backend, sides, jpegs, settings.max_batch))
            raw_single.append(raw_images_per_s(backend, sides, jpegs[: len(jpegs) // 2], 1))
            for c in clients:
                for engine, (_, address) in services.items():
                    rates[engine][c].append(asyncio.run(service_images_per_s(address, jpegs, c)))
            print(
                f"  round {round_}: raw {raw[-1]:.1f} (batch 1 {raw_single[-1]:.1f}); "
                + "; ".join(f"{e} " + " ".join(f"{rates[e][c][-1]:.1f}" for c in clients) for e in engines),
                flush=True,
            )
    finally:
        for process, _ in services.values():
            process.terminate()
        for process, _ in services.values():
            process.wait(30)
    return {
        "descriptor": descriptor_model_id(model, sides),
        "long_sides": list(sides),
        "backend": settings.engine,
        "threads": settings.threads,
        "max_batch": settings.max_batch,
        "max_wait_ms": settings.max_wait_ms,
        "clients": list(clients),
        "images": len(jpegs),
        "raw_batched_img_s": raw,
        "raw_batch1_img_s": raw_single,
        "service_img_s": {engine: {str(c): r for c, r in by_clients.items()} for engine, by_clients in rates.items()},
    }


def print_service_table(result: dict, engines: tuple[str, ...]) -> list[dict]:
    """(a) service/raw per client count (served engine), (b) onnxruntime/torch per client count."""
    raw, raw1 = max(result["raw_batched_img_s"]), max(result["raw_batch1_img_s"])
    served = result["backend"]
    other = next((e for e in engines if e != served), None)
    print(
        f"raw loop ({served}, in-process): batched {result['max_batch']} {raw:.1f} img/s "
        f"(median {statistics.median(result['raw_batched_img_s']):.1f}), batch 1 {raw1:.1f}"
    )
    header = f"{'clients':>7} {'service ' + served:>20} {'/ raw batched':>13} {'/ best raw':>10}"
    if other:
        header += f" {'service ' + other:>14} {served + ' / ' + other:>21}"
    print(header)
    rows = []
    for c in result["clients"]:
        rates = result["service_img_s"][served][str(c)]
        row = {
            "clients": c,
            "service_img_s": max(rates),
            "service_median_img_s": statistics.median(rates),
            "service_over_raw": max(rates) / raw,
            "service_over_best_raw": max(rates) / max(raw, raw1),
        }
        line = (
            f"{c:>7} {max(rates):>12.1f} ({statistics.median(rates):>5.1f}) {row['service_over_raw']:>13.2f} "
            f"{row['service_over_best_raw']:>10.2f}"
        )
        if other:
            other_rates = result["service_img_s"][other][str(c)]
            row[f"{other}_img_s"] = max(other_rates)
            row[f"{served}_over_{other}"] = max(rates) / max(other_rates)
            line += f" {max(other_rates):>6.1f} ({statistics.median(other_rates):>5.1f}) {row[f'{served}_over_{other}']:>21.2f}"
        print(line)
        rows.append(row)
    print("img/s best (median) of the rounds; goals: service / raw ≥ 0.85, onnxruntime / torch ≥ 2\n")
    return rows


# -- (c) faster ONNX Runtime paths ------------------------------------------------------------------
LEVELS = {
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


def session_forward(served: OnnxForward, path: Path, threads: int, level: str) -> OnnxForward:
    """The served OnnxForward's session options (threads, no spinning) at another graph optimisation
    level and/or on another graph (a quantised copy of the export, same inputs, outputs and model id)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = LEVELS[level]
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    forward = copy.copy(served)
    forward.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    forward.path = Path(path)
    return forward


def calibration_images(count: int) -> list[np.ndarray]:
    """Synthetic training-city images (vpr.training.synthetic_data, seed 1000): crops and queries."""
    from vpr.training.synthetic_data import FIRST_TRAINING_SEED, training_cities

    data = training_cities(
        ROOT / "var" / "bench" / "embedder-calibration", [FIRST_TRAINING_SEED], panoramas=6, queries=24
    )
    records = data.queries + data.gallery
    step = max(1, len(records) // count)
    return [decode_image(r.path).pixels for r in records[::step][:count]]


def quantize_int8(source: Path, out_dir: Path, images, long_sides, name: str, **options) -> Path:
    """int8 static quantisation (QDQ, MinMax) of the export, calibrated on `images` at each long side."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    out_dir.mkdir(parents=True, exist_ok=True)
    pre, out = out_dir / f"{source.stem}.pre.onnx", out_dir / f"{source.stem}.{name}.onnx"
    if not pre.is_file():
        quant_pre_process(str(source), str(pre))
    feeds = [
        {"images": np.ascontiguousarray(resize_long_side(p, side)[None].transpose(0, 3, 1, 2))}
        for p in images
        for side in long_sides
    ]

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.feeds = iter(feeds)

        def get_next(self):
            return next(self.feeds, None)

    quantize_static(
        str(pre),
        str(out),
        Reader(),
        quant_format=QuantFormat.QDQ,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        **options,
    )
    return out


def gardens_point_images(data: Path, count: int) -> list[np.ndarray]:
    """`count` images spread over the three traverses (for the cosine only; never calibration)."""
    paths = []
    for traverse in ("day_left", "day_right", "night_right"):
        with open(data / f"{traverse}.csv", newline="") as handle:
            paths += [data / row["path"] for row in csv.DictReader(handle)]
    step = max(1, len(paths) // count)
    return [decode_image(str(p)).pixels for p in paths[::step][:count]]


class CandidateEmbedder(Embedder):
    """A candidate's descriptors under their own id, so a store never mixes them with the served ones."""

    def __init__(self, model, long_sides, forward, tag: str):
        super().__init__(model, long_sides, forward)
        self.tag = tag

    @property
    def model_id(self) -> str:
        return f"{super().model_id}-{self.tag}"


def gardens_point_r1(embedders: dict[str, Embedder], data: Path, store: Path) -> dict[str, list[float]]:
    """Global R@1 at 25 m on bench_gardens_point's three pairs, per embedder, in a scratch store."""
    from bench_gardens_point import PAIRS, city_for, run_pair

    from vpr.api import VPR

    out = {}
    base_id = next(iter(embedders.values())).model.model_id
    for label, embedder in embedders.items():
        api = VPR(store, progress=False, embedder=embedder)
        out[label] = [
            run_pair(api, data, database, queries, city_for(database, embedder, base_id), False, 20)["R@1"]
            for database, queries in PAIRS
        ]
        print(f"  R@1 {label}: " + ", ".join(f"{r:.3f}" for r in out[label]), flush=True)
    return out


def bench_candidates(args, settings) -> dict:
    model = settings.descriptor.load_model()
    sides = long_sides_of(settings, model)
    cache = ROOT / settings.onnx_cache_dir if not settings.onnx_cache_dir.is_absolute() else settings.onnx_cache_dir
    served = OnnxForward.from_model(model, cache, settings.threads)
    out_dir = ROOT / "var" / "bench" / "embedder-candidates"
    forwards = {"served (fp32, all)": served}
    for level in ("extended", "basic"):
        forwards[f"fp32, level {level}"] = session_forward(served, served.path, settings.threads, level)
    calibration = calibration_images(args.calibration_images)
    int8 = {
        "int8 static per-channel": {"per_channel": True},
        "int8 static per-channel, reduce_range": {"per_channel": True, "reduce_range": True},
    }
    for label, options in int8.items():
        name = label.replace("int8 static ", "int8-").replace(", ", "-").replace(" ", "-").replace("_", "")
        started = time.perf_counter()
        path = quantize_int8(served.path, out_dir, calibration, sides, name, **options)
        print(f"  quantised {label} in {time.perf_counter() - started:.0f} s ({len(calibration)} images × {sides})")
        forwards[label] = session_forward(served, path, settings.threads, "all")

    gp = gardens_point_images(args.data, args.gp_images)
    reference = Embedder(model, sides, served).embed_pixels(gp)
    rows = {}
    for label, forward in forwards.items():
        got = Embedder(model, sides, forward).embed_pixels(gp)
        cosine = np.sum(got * reference, axis=1) / np.maximum(
            np.linalg.norm(got, axis=1) * np.linalg.norm(reference, axis=1), 1e-12
        )
        rows[label] = {"cosine_mean": float(cosine.mean()), "cosine_min": float(cosine.min()), "img_s": []}

    jpegs = street_like_jpegs(args.candidate_images)
    for forward in forwards.values():
        raw_images_per_s(forward, sides, jpegs[: settings.max_batch], settings.max_batch)  # warm up
    for _ in range(args.rounds):
        for label, forward in forwards.items():
            rows[label]["img_s"].append(raw_images_per_s(forward, sides, jpegs, settings.max_batch))
    base = max(rows["served (fp32, all)"]["img_s"])
    for row in rows.values():
        row["speedup"] = max(row["img_s"]) / base
        row["passes_cosine"] = row["cosine_min"] >= args.min_cosine
    worth = [
        label for label, row in rows.items() if row["passes_cosine"] and row["speedup"] > 1.0 and "served" not in label
    ]
    r1 = {}
    if worth and not args.skip_r1:
        embedders = {"served (fp32, all)": Embedder(model, sides, served)}
        for label in worth:
            tag = "".join(c if c.isalnum() else "-" for c in label).strip("-")[:24]
            embedders[label] = CandidateEmbedder(model, sides, forwards[label], tag)
        store = Path(tempfile.mkdtemp(prefix="embedder-gp-", dir=ROOT / "var" / "bench"))
        try:
            r1 = gardens_point_r1(embedders, args.data, store)
        finally:
            shutil.rmtree(store, ignore_errors=True)
        for label in worth:
            rows[label]["gp_r1"] = r1[label]
            rows[label]["gp_r1_delta"] = [c - s for c, s in zip(r1[label], r1["served (fp32, all)"])]
            rows[label]["passes_r1"] = max(abs(d) for d in rows[label]["gp_r1_delta"]) <= args.max_r1_change
        rows["served (fp32, all)"]["gp_r1"] = r1["served (fp32, all)"]
    return {
        "descriptor": descriptor_model_id(model, sides),
        "threads": settings.threads,
        "max_batch": settings.max_batch,
        "images": len(jpegs),
        "gardens_point_images_for_cosine": len(gp),
        "calibration": f"{len(calibration)} synthetic training-city images (seed 1000) at {list(sides)}",
        "candidates": rows,
    }


def print_candidates(result: dict, min_cosine: float, max_r1_change: float) -> None:
    from bench_gardens_point import PAIRS

    print(
        f"(c) faster paths vs the served one — {result['descriptor']}, {result['threads']} thread(s), batches of "
        f"{result['max_batch']}, in-process raw loop on {result['images']} JPEGs; cosine vs served on "
        f"{result['gardens_point_images_for_cosine']} Gardens Point images"
    )
    print(f"{'candidate':<40} {'img/s':>12} {'speed':>6} {'cos mean':>9} {'cos min':>8}  R@1 Δ per pair vs served")
    for label, row in result["candidates"].items():
        if "gp_r1_delta" in row:
            r1 = " ".join(f"{d:+.3f}" for d in row["gp_r1_delta"])
        elif "gp_r1" in row:
            r1 = "R@1 " + " ".join(f"{r:.3f}" for r in row["gp_r1"])
        else:
            r1 = "-"
        print(
            f"{label:<40} {max(row['img_s']):>5.1f} ({statistics.median(row['img_s']):>4.1f}) {row['speedup']:>6.2f} "
            f"{row['cosine_mean']:>9.4f} {row['cosine_min']:>8.4f}  {r1}"
        )
    met = [label for label, row in result["candidates"].items() if row.get("passes_r1") and "served" not in label]
    print(
        f"bars: faster, min cosine ≥ {min_cosine}, |Δ R@1| ≤ {max_r1_change} on every pair; met by: "
        f"{', '.join(met) if met else 'none (the served path stays)'}; pairs: "
        + ", ".join(f"{d} → {q}" for d, q in PAIRS)
        + "\n"
    )


# -- the batch-size sweep (prepared batches, no service) ----------------------------------------------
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


def prepared_sweep(args, settings) -> list[dict]:
    model = settings.descriptor.load_model()
    rows = []
    for side in long_sides_of(settings, model):
        height, width = (round(360 * side / 640), side)
        print(f"prepared batches at {width}×{height}, img/s best (median) of {args.rounds * 2} interleaved rounds")
        print(f"{'threads':>7} {'batch':>5} {'torch':>16} {'onnxruntime':>16} {'ratio':>6}")
        for threads in (1, 2):
            rates = backend_rates(model, settings, threads, (1, 4, 8), args.rounds * 2, height, width)
            for b in (1, 4, 8):
                torch_rates, ort_rates = rates["torch", b], rates["onnxruntime", b]
                row = {
                    "long_side": side,
                    "threads": threads,
                    "batch": b,
                    "torch_img_s": torch_rates,
                    "onnxruntime_img_s": ort_rates,
                    "ratio_best": max(ort_rates) / max(torch_rates),
                }
                rows.append(row)
                print(
                    f"{threads:>7} {b:>5} {max(torch_rates):>7.1f} ({statistics.median(torch_rates):>6.1f}) "
                    f"{max(ort_rates):>7.1f} ({statistics.median(ort_rates):>6.1f}) {row['ratio_best']:>6.2f}"
                )
    return rows


def service_sweep(args, base: dict) -> None:
    jpegs = street_like_jpegs(args.images)
    rows = []
    print(f"service images/s, {args.clients[-1]} clients, best of {args.rounds} rounds (raw batched loop alongside)")
    print(f"{'backend':>11} {'threads':>7} {'max_batch':>9} {'wait ms':>7} {'raw':>7} {'service':>8} {'ratio':>6}")
    for threads in (1, 2):
        for max_batch in (1, 4, 8):
            settings = load_settings(
                EmbedderSettings, args.config, **{**base, "threads": threads, "max_batch": max_batch}
            )
            row = bench_service(args, settings, jpegs, (args.clients[-1],), (settings.engine,))
            rows.append(row)
            rate = max(row["service_img_s"][settings.engine][str(args.clients[-1])])
            print(
                f"{settings.engine:>11} {threads:>7} {max_batch:>9} {settings.max_wait_ms:>7} "
                f"{max(row['raw_batched_img_s']):>7.1f} {rate:>8.1f} {rate / max(row['raw_batched_img_s']):>6.2f}",
                flush=True,
            )
    out = ROOT / "var" / "bench" / f"embedder-service-sweep-{time.strftime('%Y%m%d-%H%M%S')}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"load_avg_at_end": os.getloadavg(), "rows": rows}, indent=2))
    print(f"wrote {out}")


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    service = result["service"]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for engine, by_clients in service["service_img_s"].items():
        clients = [int(c) for c in by_clients]
        ax.plot(clients, [max(r) for r in by_clients.values()], marker="o", label=f"service, {engine}")
    ax.axhline(max(service["raw_batched_img_s"]), color="grey", linestyle=":", label=f"raw loop, {service['backend']}")
    ax.set_xscale("log", base=2)
    ax.set_xticks(service["clients"], [str(c) for c in service["clients"]])
    ax.set_xlabel("concurrent clients")
    ax.set_ylabel("images/s (best round)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.set_title(f"embedder, {service['descriptor']}")
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "deploy" / "vpr.toml", help="the cluster's file")
    parser.add_argument("--backend", default=None, help="served backend; default: the configured one")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--single-scale", action="store_true", help="long side 320 alone (the pre-2026-12-17 bench)")
    parser.add_argument("--clients", type=lambda v: tuple(int(c) for c in v.split(",")), default=(1, 8, 32))
    parser.add_argument("--images", type=int, default=48)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--skip-service", action="store_true", help="no (a) / (b)")
    parser.add_argument("--skip-candidates", action="store_true", help="no (c)")
    parser.add_argument("--skip-r1", action="store_true", help="(c) without Gardens Point R@1")
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "gardens_point")
    parser.add_argument("--gp-images", type=int, default=60, help="Gardens Point images for the cosine")
    parser.add_argument("--calibration-images", type=int, default=32)
    parser.add_argument("--candidate-images", type=int, default=32)
    parser.add_argument("--min-cosine", type=float, default=0.99)
    parser.add_argument("--max-r1-change", type=float, default=0.01)
    parser.add_argument(
        "--sweep", action="store_true", help="+ torch vs onnxruntime, prepared batches 1/4/8 × threads 1/2"
    )
    parser.add_argument(
        "--service-sweep", action="store_true", help="(a) only, for the service at threads 1/2 × max_batch 1/4/8"
    )
    args = parser.parse_args()
    base = {k: v for k, v in (("engine", args.backend), ("threads", args.threads)) if v is not None}
    if args.single_scale:
        base.update(long_sides=())  # the model's input size (320) alone
    if args.service_sweep:
        return service_sweep(args, base)
    settings = load_settings(EmbedderSettings, args.config, **base)
    default = load_settings(EmbedderSettings)  # no file: the settings' own defaults
    results: dict = {
        "machine": {
            "cpus": os.cpu_count(),
            "affinity": len(os.sched_getaffinity(0)),
            "load_avg_at_start": os.getloadavg(),
            "python": platform.python_version(),
        },
        "config": str(args.config),
        "served_as_default": settings.descriptor == default.descriptor,
    }
    print(
        f"descriptor {settings.model_name} at long sides {'+'.join(map(str, settings.long_sides)) or 'model input'}, "
        f"{settings.engine}, {settings.threads} thread(s), max_batch {settings.max_batch} "
        f"({'the settings default and ' + args.config.name if results['served_as_default'] else 'NOT the default'})\n"
    )
    if not args.skip_service:
        engines = (settings.engine, *(e for e in ("onnxruntime", "torch") if e != settings.engine))
        print(f"(a) service vs raw loop and (b) {' vs '.join(engines)}, through the service, at {args.clients} clients")
        service = bench_service(args, settings, street_like_jpegs(args.images), args.clients, engines)
        service["rows"] = print_service_table(service, engines)
        results["service"] = service
    if not args.skip_candidates and settings.engine == "onnxruntime":
        candidates = bench_candidates(args, settings)
        print_candidates(candidates, args.min_cosine, args.max_r1_change)
        results["candidates"] = candidates
    if args.sweep:
        results["prepared"] = prepared_sweep(args, settings)
    results["machine"]["load_avg_at_end"] = os.getloadavg()
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = ROOT / "var" / "bench" / f"embedder-{stamp}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, ensure_ascii=False))
    written = [str(out)]
    if "service" in results:
        plot(results, out.with_suffix(".png"))
        written.append(str(out.with_suffix(".png")))
    print(
        f"\nwrote {' and '.join(written)}  (load average {results['machine']['load_avg_at_start'][0]:.1f} at start, "
        f"{results['machine']['load_avg_at_end'][0]:.1f} at end)"
    )


if __name__ == "__main__":
    main()
