"""Inference backends behind one interface, and the start-up probe that vouches for them.

A backend takes a batch of prepared images (N, H, W, 3) uint8, all of one shape, already at the
model's input size (ImageEmbedder.prepare), and returns (N, descriptor_dim) float32 descriptors.

  TorchBackend  eager PyTorch through vpr.embedding.ImageEmbedder (the library's forward pass).
  OnnxBackend   ONNX Runtime on a graph exported by vpr.models.export_onnx from the same torch
                module, with the uint8 normalisation inside the graph. The export is cached on
                disk under the model id, so a restart (or another replica on the same volume)
                loads it instead of tracing again.

Whatever the backend, `probe_backend` compares it with eager torch on a few deterministic images of
two shapes before the replica reports SERVING; a backend that disagrees is never served.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from vpr.embedding import ImageEmbedder
from vpr.models import VPRModel, export_onnx

log = logging.getLogger(__name__)

ONNX_INPUT_CONVENTION = "uint8 RGB 0-255 (N,3,H,W)"  # what export_onnx(include_preprocess=True) records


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


class OnnxBackend:
    name = "onnxruntime"

    def __init__(self, path: Path, threads: int, *, exported: bool = False):
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1  # one batch at a time; parallelism is inside each operator
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # Idle pool threads would spin on cores the decode threads and neighbours need: on the shared
        # 2-core box at 2 threads, medians were 24-27 img/s spinning and 35-46 without (no change at 1).
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("input") != ONNX_INPUT_CONVENTION or "model_id" not in meta:
            raise ValueError(f"{path} is not a uint8-input export of vpr.models.export_onnx (metadata {meta})")
        self.path = path
        self.exported = exported  # True when this start traced the model (a cache miss)
        self.model_id = meta["model_id"]
        self.descriptor_dim = int(meta["descriptor_dim"])

    @classmethod
    def from_model(cls, model: VPRModel, cache_dir: Path, threads: int) -> OnnxBackend:
        """Load the cached export of `model`, exporting it first when there is none (or it is unreadable)."""
        path = Path(cache_dir) / f"{model.model_id}.uint8.onnx"
        if path.is_file():
            try:
                backend = cls(path, threads)
                if backend.model_id == model.model_id:
                    log.info("using cached ONNX export %s", path)
                    return backend
                log.warning("cached ONNX export %s holds model %s; exporting again", path, backend.model_id)
            except Exception as error:  # a truncated or foreign file: replace it rather than refuse to start
                log.warning("cached ONNX export %s is unreadable (%s); exporting again", path, error)
        started = time.perf_counter()
        _export_atomically(model, path)
        log.info("exported %s to ONNX in %.1fs: %s", model.model_id, time.perf_counter() - started, path)
        return cls(path, threads, exported=True)

    def run(self, batch: np.ndarray) -> np.ndarray:
        images = np.ascontiguousarray(batch.transpose(0, 3, 1, 2))
        (descriptors,) = self.session.run(["descriptors"], {"images": images})
        return descriptors.astype(np.float32, copy=False)


def _export_atomically(model: VPRModel, path: Path) -> None:
    """Export next to `path`, then rename: a reader (or a replica sharing the volume) never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, scratch = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".partial")
    os.close(handle)
    try:
        export_onnx(model, scratch, include_preprocess=True)
        os.chmod(scratch, 0o644)  # mkstemp makes it private; replicas running as other users read it too
        os.replace(scratch, path)
    except BaseException:
        Path(scratch).unlink(missing_ok=True)
        raise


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


class BackendProbeError(RuntimeError):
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
