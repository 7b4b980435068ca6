"""One forward pass: uint8 images in, global descriptors (and, on request, an intermediate block's
feature map, the re-ranker's local features) out. Two engines behind the same call:

    forward = TorchForward(model)                               # eager PyTorch (hooks capture the map)
    forward = OnnxForward.from_model(model, cache_dir, threads)  # ONNX Runtime on a cached export
    descriptors, maps = forward(batch, block=10)                # (N, D) float32, (N, C, h, w) tensor

Why ONNX Runtime at all: on this project's 2-core CPU, Lite0 runs much faster in ONNX Runtime than in
eager torch, so a multi-scale 320+512 descriptor with its local features costs less than the single-scale
one in eager torch. The export carries the block's output as a second graph output ("local_map"), so the
query's local features come out of the same pass.
The export is cached on disk under the model id and block (a restart, or another replica on the same
volume, loads it instead of tracing again), written atomically.
"""

from __future__ import annotations

import logging
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from vpr.errors import InputError
from vpr.models import export_onnx

log = logging.getLogger(__name__)

ONNX_INPUT_CONVENTION = "uint8 RGB 0-255 (N,3,H,W)"  # what export_onnx(include_preprocess=True) records
LOCAL_BLOCK = 10  # the block the ONNX export also outputs: vpr.rerank.RerankSettings.block's default
_EXPORT_LOCK = threading.Lock()


def _nchw(batch: np.ndarray) -> np.ndarray:
    if batch.dtype != np.uint8 or batch.ndim != 4 or batch.shape[-1] != 3:
        raise InputError(
            f"a forward pass takes (N, H, W, 3) uint8 images, got {batch.dtype} {batch.shape}", field="images"
        )
    return np.ascontiguousarray(batch.transpose(0, 3, 1, 2))


class TorchForward:
    """Eager torch on a VPRModel; the block's output is taken by a forward hook during the same pass.
    With `threads`, every pass runs at that many intra-op threads (an embedder replica's setting)."""

    name = "torch"

    def __init__(self, model, threads: int | None = None):
        self.model = model.eval()
        self.model_id = model.model_id
        self.descriptor_dim = model.descriptor_dim
        self.threads = threads
        if threads:
            torch.set_num_threads(threads)

    def captures(self, block: int) -> bool:
        """Whether a pass can also return this block's map (any block, by a hook)."""
        return True

    @torch.inference_mode()
    def __call__(self, batch: np.ndarray, block: int | None = None) -> tuple[np.ndarray, torch.Tensor | None]:
        if self.threads and torch.get_num_threads() != self.threads:  # per calling thread under OpenMP
            torch.set_num_threads(self.threads)
        captured: list[torch.Tensor] = []
        hook = (
            None
            if block is None
            else self.model.backbone._blocks[block].register_forward_hook(
                lambda _m, _i, output: captured.append(output)
            )
        )
        try:
            descriptors = self.model(self.model.preprocess(torch.from_numpy(_nchw(batch))))
        finally:
            if hook is not None:
                hook.remove()
        return descriptors.float().numpy(), (captured[-1] if captured else None)

    def run(self, batch: np.ndarray) -> np.ndarray:
        """Descriptors only: (N, H, W, 3) uint8 of one shape -> (N, D) float32."""
        return self(batch)[0]


class OnnxForward:
    """ONNX Runtime on a graph exported by vpr.models.export_onnx (uint8 input, normalisation inside the
    graph, outputs "descriptors" and, when exported with a local block, "local_map")."""

    name = "onnxruntime"

    def __init__(self, path: str | Path, threads: int, *, exported: bool = False):
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1  # one batch at a time; parallelism is inside each operator
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # Idle pool threads would spin on cores the decode threads and neighbours need: on the shared
        # 2-core box at 2 threads, throughput was clearly higher without spinning (no change at 1 thread).
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("input") != ONNX_INPUT_CONVENTION or "model_id" not in meta:
            raise ValueError(f"{path} is not a uint8-input export of vpr.models.export_onnx (metadata {meta})")
        self.path = Path(path)
        self.exported = exported  # True when this start traced the model (a cache miss)
        self.model_id = meta["model_id"]
        self.descriptor_dim = int(meta["descriptor_dim"])
        self.local_block = int(meta["local_block"]) if meta.get("local_block") else None

    @classmethod
    def from_model(cls, model, cache_dir: str | Path, threads: int, local_block: int | None | str = "auto"):
        """Load the cached export of `model` (with `local_block`'s map as a second output; "auto": LOCAL_BLOCK
        for a Lite0 backbone, the only one with local features, else none), exporting it first when there
        is none (or it is unreadable, or holds another model)."""
        if local_block == "auto":
            local_block = LOCAL_BLOCK if hasattr(model.backbone, "_blocks") else None
        suffix = f".b{local_block}" if local_block is not None else ""
        path = Path(cache_dir) / f"{model.model_id}{suffix}.uint8.onnx"
        # torch.onnx.export keeps process-wide state and refuses to run twice at once (shards of several
        # cities in one process loaded their models together and one export failed): one at a time, and a
        # caller that waited finds the file the other wrote.
        with _EXPORT_LOCK:
            if path.is_file():
                try:
                    forward = cls(path, threads)
                    if forward.model_id == model.model_id and forward.local_block == local_block:
                        log.info("using cached ONNX export %s", path)
                        return forward
                    log.warning(
                        "cached ONNX export %s holds model %s (block %s); exporting again",
                        path,
                        forward.model_id,
                        forward.local_block,
                    )
                except Exception as error:  # a truncated or foreign file: replace it rather than refuse to start
                    log.warning("cached ONNX export %s is unreadable (%s); exporting again", path, error)
            started = time.perf_counter()
            _export_atomically(model, path, local_block)
            log.info("exported %s to ONNX in %.1fs: %s", model.model_id, time.perf_counter() - started, path)
            return cls(path, threads, exported=True)

    def captures(self, block: int) -> bool:
        """Whether a pass can also return this block's map (only the one exported as "local_map")."""
        return block == self.local_block

    def __call__(self, batch: np.ndarray, block: int | None = None) -> tuple[np.ndarray, torch.Tensor | None]:
        if block is not None and block != self.local_block:
            raise InputError(
                f"this ONNX export outputs block {self.local_block}'s map, not block {block}", field="block"
            )
        names = ["descriptors"] + (["local_map"] if block is not None else [])
        outputs = self.session.run(names, {"images": _nchw(batch)})
        maps = torch.from_numpy(outputs[1]) if block is not None else None
        return outputs[0].astype(np.float32, copy=False), maps

    def run(self, batch: np.ndarray) -> np.ndarray:
        """Descriptors only: (N, H, W, 3) uint8 of one shape -> (N, D) float32."""
        return self(batch)[0]


def _export_atomically(model, path: Path, local_block: int | None) -> None:
    """Export next to `path`, then rename: a reader (or a replica sharing the volume) never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, scratch = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".partial")
    os.close(handle)
    try:
        export_onnx(model, scratch, include_preprocess=True, local_block=local_block)
        os.chmod(scratch, 0o644)  # mkstemp makes it private; replicas running as other users read it too
        os.replace(scratch, path)
    except BaseException:
        Path(scratch).unlink(missing_ok=True)
        raise


def build_forward(engine: str, model, *, threads: int = 1, cache_dir: str | Path = "var/onnx-cache"):
    """ "torch" or "onnxruntime" (a Lite0 exported with LOCAL_BLOCK's map as a second output)."""
    if engine == "torch":
        return TorchForward(model)
    if engine == "onnxruntime":
        return OnnxForward.from_model(model, cache_dir, threads)
    raise InputError(f"unknown engine {engine!r}; allowed: torch, onnxruntime", field="engine")
