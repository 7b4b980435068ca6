"""Global-descriptor models: backbone (cut at a conv layer) + pooling + optional projection.

from vpr.models import load_model
model = load_model()                       # "lite0-gem", ImageNet EfficientNet-Lite0, offline
with torch.inference_mode():
    desc = model(model.preprocess(uint8_images))   # (N, model.descriptor_dim), L2-normalised
model.model_id                             # e.g. "lite0-gem-320-d1280-<12 hex>"
"""

from vpr.models.checkpoints import FAMILIES, apply_checkpoint, detect_family, read_checkpoint, save_checkpoint
from vpr.models.export import export_onnx
from vpr.models.model import (
    DEFAULT_MODEL,
    MODEL_CONFIGS,
    ModelConfig,
    VPRModel,
    compute_model_id,
    fit_netvlad,
    fit_projection,
    load_model,
    normalize_images,
)
from vpr.models.pooling import CMAP, GeM, L2Norm, NetVLAD

__all__ = [
    "DEFAULT_MODEL",
    "MODEL_CONFIGS",
    "ModelConfig",
    "VPRModel",
    "load_model",
    "fit_projection",
    "fit_netvlad",
    "save_checkpoint",
    "read_checkpoint",
    "apply_checkpoint",
    "detect_family",
    "FAMILIES",
    "compute_model_id",
    "normalize_images",
    "export_onnx",
    "GeM",
    "NetVLAD",
    "CMAP",
    "L2Norm",
]
