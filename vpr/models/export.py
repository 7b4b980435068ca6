"""ONNX export of a VPRModel with dynamic batch / height / width.

Uses the TorchScript-based exporter (dynamo=False): the torch.export-based default needs the
`onnxscript` package, which is not installed. The model's forward has no data-dependent Python control
flow, and Lite0's static "same" padding is a constant Pad, so one trace serves every input size.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import nn

from vpr.models.model import VPRModel, normalize_images


class _WithPreprocess(nn.Module):
    """uint8 RGB (N, 3, H, W) in, descriptors out: the normalisation travels inside the ONNX graph."""

    def __init__(self, model: VPRModel):
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.model(normalize_images(images.float(), self.model.config.normalization))


class _WithLocalMap(nn.Module):
    """The same, plus the output of backbone block `block` (N, C, h, w): the re-ranker's local features
    from the global pass itself (vpr.forward.OnnxForward)."""

    def __init__(self, net: nn.Module, model: VPRModel, block: int):
        super().__init__()
        self.net, self.model, self.block = net, model, block

    def forward(self, images: torch.Tensor):
        captured = []
        hook = self.model.backbone._blocks[self.block].register_forward_hook(
            lambda _m, _i, output: captured.append(output)
        )
        try:
            descriptors = self.net(images)
        finally:
            hook.remove()
        return descriptors, captured[-1]


def export_onnx(
    model: VPRModel,
    path: str | Path,
    *,
    sample_size: tuple[int, int] | None = None,
    include_preprocess: bool = False,
    opset: int = 17,
    local_block: int | None = None,
) -> Path:
    """Write `model` to `path` as ONNX. Input "images": normalised float32 (N, 3, H, W), or uint8 0-255
    with include_preprocess=True; output "descriptors" (N, D). model_id, name, descriptor_dim,
    input_long_side, normalization and the input convention are stored as ONNX metadata. With
    `local_block`, a second output "local_map" is that backbone block's activations (N, C, h, w)."""
    # onnx is slow to import (its ml_dtypes extension) and only an export needs it: imported here, not on every
    # import of vpr.models (every CLI start, through vpr.api).
    import onnx  # noqa: PLC0415

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = sample_size or model.target_size(3, 4)
    net = _WithPreprocess(model) if include_preprocess else model
    outputs, axes = ["descriptors"], {"images": {0: "batch", 2: "height", 3: "width"}, "descriptors": {0: "batch"}}
    if local_block is not None:
        net = _WithLocalMap(net, model, local_block)
        outputs.append("local_map")
        axes["local_map"] = {0: "batch", 2: "map_height", 3: "map_width"}
    dtype = torch.uint8 if include_preprocess else torch.float32
    sample = torch.zeros(1, 3, h, w, dtype=dtype)
    was_training = model.training
    model.eval()
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # legacy-exporter deprecation and tracer notices
            torch.onnx.export(
                net,
                (sample,),
                str(path),
                dynamo=False,
                opset_version=opset,
                input_names=["images"],
                output_names=outputs,
                dynamic_axes=axes,
            )
    finally:
        model.train(was_training)
    proto = onnx.load(str(path))
    meta = {
        "model_id": model.model_id,
        "name": model.name,
        "descriptor_dim": str(model.descriptor_dim),
        "input_long_side": str(model.input_long_side),
        "normalization": model.config.normalization,
        "input": "uint8 RGB 0-255 (N,3,H,W)" if include_preprocess else "normalised float32 (N,3,H,W)",
    }
    if local_block is not None:
        meta["local_block"] = str(local_block)
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(proto, str(path))
    return path
