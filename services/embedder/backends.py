"""Inference backends behind one interface, and the start-up probe that vouches for them.

A backend takes a batch of prepared images (N, H, W, 3) uint8, all of one shape, already at the
model's input size (ImageEmbedder.prepare), and returns (N, descriptor_dim) float32 descriptors.

  TorchBackend  eager PyTorch through vpr.embedding.ImageEmbedder (the library's forward pass).
  OnnxBackend   ONNX Runtime on a graph exported by vpr.models.export_onnx from the same torch
                module, with the uint8 normalisation inside the graph (vpr.forward.OnnxForward:
                cached on disk under the model id, so a restart, or another replica on the same
                volume, loads it instead of tracing again).

Whatever the backend, `probe_backend` compares it with eager torch on a few deterministic images of
two shapes before the replica reports SERVING; a backend that disagrees is never served.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from services.runtime import RefusedToServe
from vpr.embedding import ImageEmbedder
from vpr.forward import OnnxForward
from vpr.models import VPRModel

log = logging.getLogger(__name__)


class InferenceBackend(Protocol):
    name: str            # "torch" | "onnxruntime": the metrics label and EmbedderInfo.backend
    model_id: str
    descriptor_dim: int

    def run(self, batch: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) uint8 of one shape -> (N, descriptor_dim) float32, L2-normalised."""


class TorchBackend:
    name = "torch"

    def __init__(self, embedder: ImageEmbedder, threads: int):
        self.embedder = embedder
        self.threads = threads
        self.model_id = embedder.model_id
        self.descriptor_dim = embedder.descriptor_dim
        torch.set_num_threads(threads)

    def run(self, batch: np.ndarray) -> np.ndarray:
        # torch's intra-op thread count is per calling thread under OpenMP: set it where we run.
        if torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        return self.embedder.embed_prepared(list(batch))


class OnnxBackend(OnnxForward):
    """vpr.forward.OnnxForward as a backend: the cached export (whose second output, the local block's
    map, gives re-ranked queries their local features from the same pass), descriptors only here."""

    def run(self, batch: np.ndarray) -> np.ndarray:
        return self(batch)[0]


def build_backend(name: str, model: VPRModel, *, threads: int, max_batch: int,
                  onnx_cache_dir: Path) -> tuple[InferenceBackend, ImageEmbedder]:
    """The chosen backend plus the eager-torch reference it must agree with."""
    reference = ImageEmbedder(model, batch_size=max_batch)
    torch.set_num_threads(threads)
    if name == "torch":
        return TorchBackend(reference, threads), reference
    if name == "onnxruntime":
        return OnnxBackend.from_model(model, onnx_cache_dir, threads), reference
    raise ValueError(f"unknown backend {name!r}; allowed: torch, onnxruntime")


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
        channels = [127 + 120 * np.sin(xs / rng.uniform(5, 40) + ys / rng.uniform(5, 40) + rng.uniform(0, 6))
                    for _ in range(3)]
        image = np.stack(channels, axis=-1)
        image[rng.integers(0, height // 2):, : rng.integers(width // 4, width)] *= 0.4  # a dark block
        images.append(prepare(np.clip(image, 0, 255).astype(np.uint8)))
    return images


def probe_backend(backend: InferenceBackend, reference: ImageEmbedder, min_cosine: float) -> ProbeReport:
    """Raise BackendProbeError unless every probe descriptor has cosine ≥ min_cosine with eager torch."""
    if backend.model_id != reference.model_id:
        raise BackendProbeError(f"backend serves model {backend.model_id}, torch module is {reference.model_id}")
    images = probe_images(reference.prepare)
    by_shape: dict[tuple, list[int]] = {}
    for index, image in enumerate(images):
        by_shape.setdefault(image.shape, []).append(index)
    expected = reference.embed_prepared(images)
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
        raise BackendProbeError(f"backend {backend.name} disagrees with eager torch on the probe images: "
                                f"cosine {worst:.6f} < required {min_cosine} (shapes {shapes}); refusing to serve")
    return ProbeReport(min_cosine=worst, shapes=shapes, seconds_per_image=elapsed / len(images))
