"""The inference backend is a forward engine of vpr.forward, and the start-up probe vouches for it.

A backend takes a batch of prepared images (N, H, W, 3) uint8, all of one shape, already resized, and
returns (N, descriptor_dim) float32 descriptors (`run`):

  torch         vpr.forward.TorchForward, eager PyTorch at the replica's thread count.
  onnxruntime   vpr.forward.OnnxForward on a graph exported by vpr.models.export_onnx from the same torch
                module, with the uint8 normalisation inside the graph (cached on disk under the model id, so
                a restart, or another replica on the same volume, loads it instead of tracing again; its
                second output, the local block's map, gives re-ranked queries their local features from the
                same pass).

Whatever the backend, `probe_backend` compares it with eager torch on a few deterministic images of
two shapes before the replica reports SERVING; a backend that disagrees is never served.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.runtime import RefusedToServe
from vpr.forward import OnnxForward, TorchForward, build_forward
from vpr.images import resize_long_side
from vpr.models import VPRModel

log = logging.getLogger(__name__)

InferenceBackend = TorchForward | OnnxForward


def build_backend(
    engine: str, model: VPRModel, *, threads: int, onnx_cache_dir: Path
) -> tuple[InferenceBackend, TorchForward]:
    """The chosen engine plus the eager-torch reference it must agree with (its own instance, even when the
    engine is torch too)."""
    reference = TorchForward(model, threads=threads)
    if engine == "torch":
        return TorchForward(model, threads=threads), reference
    return build_forward(engine, model, threads=threads, cache_dir=onnx_cache_dir), reference


class BackendProbeError(RefusedToServe):
    """The backend's descriptors disagree with eager torch: serving them would poison galleries."""


@dataclass(frozen=True)
class ProbeReport:
    min_cosine: float
    shapes: tuple[tuple[int, int], ...]
    seconds_per_image: float  # measured on the second (warm) pass; seeds the batcher's retry-after estimate


def probe_images(prepare) -> list[np.ndarray]:
    """Three deterministic, structured images in two aspect ratios (16:9 landscape, 3:4 portrait)."""
    images = []
    for seed, (height, width) in enumerate([(360, 640), (360, 640), (640, 480)]):
        rng = np.random.default_rng(seed)
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
        channels = [
            127 + 120 * np.sin(xs / rng.uniform(5, 40) + ys / rng.uniform(5, 40) + rng.uniform(0, 6)) for _ in range(3)
        ]
        image = np.stack(channels, axis=-1)
        image[rng.integers(0, height // 2) :, : rng.integers(width // 4, width)] *= 0.4  # a dark block
        images.append(prepare(np.clip(image, 0, 255).astype(np.uint8)))
    return images


def probe_backend(backend: InferenceBackend, reference: TorchForward, min_cosine: float) -> ProbeReport:
    """Raise BackendProbeError unless every probe descriptor has cosine ≥ min_cosine with eager torch."""
    if backend.model_id != reference.model_id:
        raise BackendProbeError(f"backend serves model {backend.model_id}, torch module is {reference.model_id}")
    images = probe_images(lambda pixels: resize_long_side(pixels, reference.model.input_long_side))
    by_shape: dict[tuple, list[int]] = {}
    for index, image in enumerate(images):
        by_shape.setdefault(image.shape, []).append(index)
    expected = np.zeros((len(images), reference.descriptor_dim), np.float32)
    for indices in by_shape.values():
        expected[indices] = reference(np.stack([images[i] for i in indices]))[0]  # the pass itself, not `run`
    got = np.zeros_like(expected)
    elapsed = 0.0
    for _ in range(2):  # first pass warms the backend up (kernel selection per shape); time the second
        started = time.perf_counter()
        for indices in by_shape.values():
            got[indices] = backend.run(np.stack([images[i] for i in indices]))
        elapsed = time.perf_counter() - started
    if got.shape != expected.shape:
        raise BackendProbeError(f"backend {backend.name} returned shape {got.shape}, expected {expected.shape}")
    norms = np.linalg.norm(got, axis=1) * np.linalg.norm(expected, axis=1)
    cosines = np.sum(got * expected, axis=1) / np.maximum(norms, 1e-12)
    worst = float(np.nan_to_num(cosines, nan=-1.0).min())
    shapes = tuple((shape[0], shape[1]) for shape in by_shape)
    if worst < min_cosine:
        raise BackendProbeError(
            f"backend {backend.name} disagrees with eager torch on the probe images: "
            f"cosine {worst:.6f} < required {min_cosine} (shapes {shapes}); refusing to serve"
        )
    return ProbeReport(min_cosine=worst, shapes=shapes, seconds_per_image=elapsed / len(images))
