"""The descriptor spec: which model, weights, input size, scales and engine make a gallery's descriptors.

    spec = DescriptorSpec(model_name="lite0-gem", long_sides=(320, 512), engine="onnxruntime")
    embedder = spec.embedder(cache_dir="var/onnx-cache")   # a vpr.embedding.Embedder
    embedder.model_id                                      # what the gallery's manifest must say

Every tier that computes or checks descriptors builds them from a spec: the Python API and the CLI
(vpr.api.VPR), the embedder service and the shard (services.settings.DescriptorSettings.descriptor).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from vpr.embedding import Embedder
from vpr.forward import build_forward
from vpr.models import DEFAULT_MODEL, VPRModel, load_model
from vpr.multiscale import DEFAULT_LONG_SIDES

ENGINES = ("onnxruntime", "torch")


@dataclass(frozen=True)
class DescriptorSpec:
    model_name: str = DEFAULT_MODEL
    checkpoint: Path | None = None
    input_long_side: int | None = None  # overrides the model's own input size (changes the model id)
    long_sides: tuple[int, ...] = DEFAULT_LONG_SIDES  # () = the model's input size alone
    engine: str = "torch"  # "torch" or "onnxruntime" (vpr.forward)

    def load_model(self) -> VPRModel:
        overrides = {"input_long_side": self.input_long_side} if self.input_long_side else {}
        return load_model(self.model_name, self.checkpoint, **overrides)

    def embedder(
        self, *, model: VPRModel | None = None, forward=None, threads: int = 1, cache_dir: str | Path = "var/onnx-cache"
    ) -> Embedder:
        """The model at this spec's scales, each pass run by its engine. An already loaded `model`, or an
        already built `forward` engine for it, is used instead of loading or exporting again."""
        model = model if model is not None else self.load_model()
        forward = (
            forward if forward is not None else build_forward(self.engine, model, threads=threads, cache_dir=cache_dir)
        )
        return Embedder(model, self.long_sides, forward)
