"""VPRModel = backbone (cut at a conv layer) + pooling + optional fc + optional fitted projection.

One global descriptor per image. Everything that changes the descriptors (config, every weight, input
size) goes into `model_id`, which galleries store so descriptors of different models never mix.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vpr.errors import CorruptFileError, InputError, NotFoundError
from vpr.models.backbones import BACKBONES, LITE0_NUM_BLOCKS, build_backbone
from vpr.models.checkpoints import apply_checkpoint, read_checkpoint
from vpr.models.pooling import POOLINGS, NetVLAD, build_pooling
from vpr.models.projection import check_whiten, fit_pca, make_projection

MODEL_CODE_VERSION = 1  # hashed into every model id: bump when forward() semantics change
INIT_SEED = 0  # random-init weights are seeded so an untrained model has the same id in every process
NORMALIZATIONS = ("lite", "imagenet")
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ModelConfig:
    """Architecture + input convention. Canonicalised on construction (e.g. truncate "conv4" ->
    "layer3", normalization None -> the backbone's own), so equal models have equal configs and ids."""

    backbone: str  # "lite0" | "resnet18" | "resnet34" | "resnet50" | "resnet101" | "resnet152"
    pooling: str = "gem"  # "gem" | "netvlad" | "cmap"
    truncate: str | int | None = None  # resnet: "layer4" (default) | "layer3" (= "conv4"); lite0: None | block 0..15
    l2_before: bool = False  # L2-normalise each location's feature before pooling
    l2_after: bool = True  # L2-normalise the final descriptor (also re-applied after projection)
    dropout: float = 0.0  # after pooling, training only
    projection_dim: int | None = None  # fitted PCA / whitening output dim (see fit_projection)
    whiten: bool | float = False  # the fraction of a whitening (vpr.models.projection.fit_pca)
    input_long_side: int = 320  # images are resized so their long side is this (see target_size)
    normalization: str | None = None  # "lite": (x-127)/128 on 0-255; "imagenet": mean/std on 0-1
    netvlad_clusters: int = 64
    fc_dim: int | None = None  # CosPlace-style Linear after pooling
    cmap_kernel: int = 3  # local max-pool size for CMAP

    def __post_init__(self):
        def bad(field, msg):
            raise InputError(msg, field=field)

        if self.backbone not in BACKBONES:
            bad("backbone", f"unknown backbone {self.backbone!r}; allowed: {', '.join(BACKBONES)}")
        if self.pooling not in POOLINGS:
            bad("pooling", f"unknown pooling {self.pooling!r}; allowed: {', '.join(POOLINGS)}")
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        t = self.truncate
        if self.backbone == "lite0":
            if t in (None, "head", "full"):
                t = None
            elif isinstance(t, str) and t.isdigit():
                t = int(t)
            if t is not None and (isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < LITE0_NUM_BLOCKS):
                bad("truncate", f"lite0 truncate must be None or a block index 0..{LITE0_NUM_BLOCKS - 1}, got {t!r}")
        else:
            t = {None: "layer4", "layer4": "layer4", "conv5": "layer4", "layer3": "layer3", "conv4": "layer3"}.get(t, t)
            if t not in ("layer3", "layer4"):
                bad("truncate", f"ResNet truncate must be 'layer4'/'conv5' or 'layer3'/'conv4', got {t!r}")
        set_("truncate", t)
        if self.normalization is None:
            set_("normalization", "lite" if self.backbone == "lite0" else "imagenet")
        if self.normalization not in NORMALIZATIONS:
            bad("normalization", f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}")
        for k in ("l2_before", "l2_after"):
            set_(k, bool(getattr(self, k)))
        whiten = check_whiten(self.whiten)
        # none and full whitening stay the booleans they were, so that those models keep their ids
        set_("whiten", bool(whiten) if whiten in (0, 1) else whiten)
        if not 0.0 <= float(self.dropout) < 1.0:
            bad("dropout", f"dropout must be in [0, 1), got {self.dropout}")
        set_("dropout", float(self.dropout))
        for k, lo in (("input_long_side", 32), ("netvlad_clusters", 1), ("cmap_kernel", 1)):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                bad(k, f"{k} must be an integer >= {lo}, got {v!r}")
        for k in ("projection_dim", "fc_dim"):
            v = getattr(self, k)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                bad(k, f"{k} must be a positive integer or None, got {v!r}")
        if self.cmap_kernel % 2 == 0:
            bad("cmap_kernel", f"cmap_kernel must be odd, got {self.cmap_kernel}")


_C = ModelConfig
_GEM_L2 = dict(l2_before=True, l2_after=True)
MODEL_CONFIGS: dict[str, ModelConfig] = {
    # Off-the-shelf ImageNet EfficientNet-Lite0: the only pretrained weights available offline.
    "lite0-gem": _C("lite0", "gem"),
    "lite0-cmap": _C("lite0", "cmap"),
    # NetVLAD on the last MBConv block (320 ch, before the 1280-ch head) keeps D = 32*320 = 10240;
    # centroids are random until fit_netvlad(model, features).
    "lite0-netvlad": _C("lite0", "netvlad", truncate=15, l2_before=True, netvlad_clusters=32),
    # Random-init ResNets (load torchvision-layout weights with checkpoint=...).
    "resnet18-gem": _C("resnet18", "gem"),
    "resnet50-gem": _C("resnet50", "gem"),
    "resnet101-gem": _C("resnet101", "gem"),
    # CosPlace / EigenPlaces: [L2, GeM, Linear, L2] on layer4; published at 512 px. fc_dim = the released
    # descriptor size (override fc_dim= for the other released sizes).
    **{
        f"{fam}-resnet{d}": _C(f"resnet{d}", "gem", fc_dim=fc, input_long_side=512, **_GEM_L2)
        for fam in ("cosplace", "eigenplaces")
        for d, fc in ((18, 512), (50, 2048), (101, 2048))
    },
    # deep-visual-geo-localization-benchmark, ResNet "conv4" cut (layer3), trained on 640x480 images.
    # Upstream GeM leaves the output unnormalised; we L2 it (same ranking under cosine search).
    "deepvg-resnet18-gem": _C("resnet18", "gem", truncate="layer3", input_long_side=640, **_GEM_L2),
    "deepvg-resnet18-netvlad": _C("resnet18", "netvlad", truncate="layer3", input_long_side=640, **_GEM_L2),
    "deepvg-resnet50-gem": _C("resnet50", "gem", truncate="layer3", input_long_side=640, **_GEM_L2),
    "deepvg-resnet50-netvlad": _C("resnet50", "netvlad", truncate="layer3", input_long_side=640, **_GEM_L2),
}
DEFAULT_MODEL = "lite0-gem"


def normalize_images(x: torch.Tensor, normalization: str) -> torch.Tensor:
    """Float pixels 0-255 (N, 3, H, W) -> network input. Shared by preprocess() and the ONNX wrapper."""
    if normalization == "lite":
        return (x - 127.0) / 128.0
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x / 255.0 - mean) / std


class VPRModel(nn.Module):
    """Build with load_model(). forward() takes *normalised* float input (see preprocess)."""

    code_version = MODEL_CODE_VERSION

    def __init__(self, config: ModelConfig, name: str = "custom", *, pretrained: bool = True):
        super().__init__()
        self.config, self.name = config, name
        with torch.random.fork_rng(devices=[]):  # seeded init, without touching the caller's RNG
            torch.manual_seed(INIT_SEED)
            self.backbone = build_backbone(config.backbone, config.truncate, pretrained=pretrained)
            self.pool, pool_dim = build_pooling(
                config.pooling,
                self.backbone.out_channels,
                clusters=config.netvlad_clusters,
                cmap_kernel=config.cmap_kernel,
            )
            self.dropout = nn.Dropout(config.dropout) if config.dropout else nn.Identity()
            self.fc = nn.Linear(pool_dim, config.fc_dim) if config.fc_dim else None
            self.pre_projection_dim = config.fc_dim or pool_dim
            if config.projection_dim and config.projection_dim > self.pre_projection_dim:
                raise InputError(
                    f"projection_dim {config.projection_dim} exceeds the descriptor dim {self.pre_projection_dim}",
                    field="projection_dim",
                )
            self.projection = (
                make_projection(self.pre_projection_dim, config.projection_dim) if config.projection_dim else None
            )
        self.weights_source = (
            "imagenet (efficientnet-lite0 package)"
            if pretrained and config.backbone == "lite0"
            else f"random init (seed {INIT_SEED})"
        )
        self._id_cache: tuple | None = None

    # -- shapes and ids ---------------------------------------------------------------------------
    @property
    def descriptor_dim(self) -> int:
        return self.config.projection_dim or self.pre_projection_dim

    @property
    def input_long_side(self) -> int:
        return self.config.input_long_side

    @property
    def model_id(self) -> str:
        """'<name>-<long side>-d<dim>-<12 hex>' over config + all weights. Cached, and recomputed when
        any tensor changes: the key watches each tensor's storage and in-place version counter (BN
        running stats are updated without bumping theirs, but num_batches_tracked is bumped with them)."""
        key = tuple((k, v.data_ptr(), v._version, tuple(v.shape)) for k, v in self.state_dict().items())
        if self._id_cache is None or self._id_cache[0] != (self.name, self.config, key):
            self._id_cache = ((self.name, self.config, key), compute_model_id(self))
        return self._id_cache[1]

    def target_size(self, height: int, width: int) -> tuple[int, int]:
        """(h, w) keeping the aspect ratio with the long side = input_long_side. Sizes that are multiples of
        32 match Lite0's TF "SAME" padding exactly; other sizes work, shifted by at most a pixel."""
        s = self.config.input_long_side / max(height, width)
        return max(1, round(height * s)), max(1, round(width * s))

    # -- inference --------------------------------------------------------------------------------
    def preprocess(self, images: torch.Tensor | np.ndarray, *, resize: bool = False) -> torch.Tensor:
        """uint8 RGB (N, 3, H, W), 0-255 -> normalised float32 per config.normalization ("lite":
        (x - 127) / 128; "imagenet": (x/255 - mean) / std). resize=True first scales to target_size."""
        if isinstance(images, np.ndarray):
            images = torch.from_numpy(images)
        if (
            not isinstance(images, torch.Tensor)
            or images.dtype != torch.uint8
            or images.ndim != 4
            or images.shape[1] != 3
        ):
            got = f"{images.dtype} {tuple(images.shape)}" if isinstance(images, torch.Tensor) else type(images).__name__
            raise InputError(f"preprocess expects a uint8 RGB tensor of shape (N, 3, H, W), got {got}", field="images")
        x = images.float()
        if resize:
            x = F.interpolate(
                x, size=self.target_size(*x.shape[-2:]), mode="bilinear", align_corners=False, antialias=True
            )
        return normalize_images(x, self.config.normalization)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Backbone feature map (N, C, h, w) for normalised input (before l2_before / pooling)."""
        self._check_input(x)
        return self.backbone(x)

    def forward_unprojected(self, x: torch.Tensor) -> torch.Tensor:
        """Descriptors before the fitted projection (what fit_projection expects)."""
        return self.aggregate_unprojected(self.features(x))

    def aggregate(self, f: torch.Tensor) -> torch.Tensor:
        """A backbone feature map (N, C, h, w) -> descriptors: everything forward() does after the backbone
        (training runs the backbone's last stages and this on cached feature maps)."""
        d = self.aggregate_unprojected(f)
        if self.projection is not None:
            d = self.projection(d)
            if self.config.l2_after:
                d = F.normalize(d, p=2.0, dim=1)
        return d

    def aggregate_unprojected(self, f: torch.Tensor) -> torch.Tensor:
        if self.config.l2_before:
            f = F.normalize(f, p=2.0, dim=1)
        d = self.dropout(self.pool(f))
        if self.fc is not None:
            d = self.fc(d)
        return F.normalize(d, p=2.0, dim=1) if self.config.l2_after else d

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised float (N, 3, H, W) -> descriptors (N, descriptor_dim)."""
        return self.aggregate(self.features(x))

    def _check_input(self, x) -> None:
        # dtype/rank are static under tracing; shape values are skipped there so export stays dynamic
        if not isinstance(x, torch.Tensor) or not x.is_floating_point() or x.ndim != 4:
            raise InputError(
                "model input must be a float tensor (N, 3, H, W); use preprocess() on uint8 images", field="images"
            )
        if not torch.jit.is_tracing() and x.shape[1] != 3:
            raise InputError(f"model input must have 3 channels, got {x.shape[1]}", field="images")


def compute_model_id(model: VPRModel) -> str:
    """sha256 over code version, config (incl. input size, normalisation), descriptor dim and every
    state tensor (key, dtype, shape, bytes) in key order. BN num_batches_tracked is skipped: it counts
    training steps and does not change descriptors."""
    h = hashlib.sha256(f"vpr-model-id/{MODEL_CODE_VERSION}\n".encode())
    h.update(json.dumps(dataclasses.asdict(model.config), sort_keys=True).encode())
    h.update(f"\ndim={model.descriptor_dim}\n".encode())
    for key, t in model.state_dict().items():
        if key.endswith("num_batches_tracked"):
            continue
        t = t.detach().cpu().contiguous()
        h.update(f"{key}|{t.dtype}|{tuple(t.shape)}\n".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy())
    prefix = re.sub(r"[^A-Za-z0-9._+-]+", "-", model.name)
    return f"{prefix}-{model.config.input_long_side}-d{model.descriptor_dim}-{h.hexdigest()[:12]}"


def _suggest(family: str) -> list[str]:
    stem = {
        "cosplace": ("cosplace-", "eigenplaces-"),
        "eigenplaces": ("eigenplaces-", "cosplace-"),
        "deepvg": ("deepvg-",),
        "torchvision": ("resnet",),
        "efficientnet": ("lite0-",),
    }.get(family, ())
    return [n for n in MODEL_CONFIGS if n.startswith(stem)]


def load_model(
    name: str = DEFAULT_MODEL, checkpoint: str | Path | None = None, *, family: str | None = None, **overrides
) -> VPRModel:
    """Build a named model (MODEL_CONFIGS) in eval mode. checkpoint: a file in any layout of
    vpr.models.checkpoints (auto-detected, or family=...); for our own "vpr" checkpoints the file's
    name and config are used and `name` is ignored. overrides: ModelConfig fields (e.g. fc_dim=512)."""
    ckpt = read_checkpoint(checkpoint, family) if checkpoint is not None else None
    if ckpt is not None and ckpt.family == "vpr":
        try:
            config = ModelConfig(**ckpt.config)
        except (TypeError, InputError) as exc:
            raise CorruptFileError(f"invalid model config in checkpoint ({exc})", source=ckpt.path) from None
        name = ckpt.name or name
    else:
        if name not in MODEL_CONFIGS:
            raise NotFoundError(f"unknown model {name!r}; allowed: {', '.join(MODEL_CONFIGS)}", field="model")
        config = MODEL_CONFIGS[name]
    if overrides:
        allowed = [f.name for f in dataclasses.fields(ModelConfig)]
        unknown = sorted(set(overrides) - set(allowed))
        if unknown:
            raise InputError(f"unknown model option(s) {unknown}; allowed: {', '.join(allowed)}", field=unknown[0])
        config = dataclasses.replace(config, **overrides)
    model = VPRModel(config, name, pretrained=ckpt is None)
    if ckpt is not None:
        apply_checkpoint(model, ckpt, model_name=name, suggest=_suggest(ckpt.family))
        model.weights_source = f"checkpoint {ckpt.path} ({ckpt.family})"
        if (
            ckpt.family == "vpr"
            and not overrides
            and ckpt.model_id
            and ckpt.extra.get("model_code_version") == MODEL_CODE_VERSION
            and model.model_id != ckpt.model_id
        ):
            raise CorruptFileError(
                f"weights do not reproduce the stored model id {ckpt.model_id} (got {model.model_id})",
                source=ckpt.path,
                field="model_id",
            )
    return model.eval()


def fit_projection(model: VPRModel, descriptors: np.ndarray, dim: int, whiten: float = False) -> VPRModel:
    """New model whose descriptors are projected to `dim` by PCA (whiten=False), PCA-whitening (True) or a
    fraction of it (fit_pca), fitted on `descriptors` = model.forward_unprojected(...) outputs (n > dim rows).
    Replaces any previous projection; the new model has a new config and id; `model` is unchanged."""
    d = np.asarray(descriptors.detach().cpu() if isinstance(descriptors, torch.Tensor) else descriptors)
    if d.ndim != 2 or d.shape[1] != model.pre_projection_dim:
        raise InputError(
            f"fit_projection needs (n, {model.pre_projection_dim}) descriptors from "
            f"forward_unprojected(), got shape {d.shape}",
            field="descriptors",
        )
    a, b = fit_pca(d, dim, whiten)
    new = copy.deepcopy(model)
    new.config = dataclasses.replace(model.config, projection_dim=dim, whiten=whiten)
    new.projection = nn.Linear(model.pre_projection_dim, dim)
    with torch.no_grad():
        new.projection.weight.copy_(torch.from_numpy(a))
        new.projection.bias.copy_(torch.from_numpy(b))
    kind = {0: "", 1: "whitened "}.get(float(whiten), f"{float(whiten):g}-whitened ")
    new.weights_source = f"{model.weights_source} + {kind}PCA-{dim}"
    new._id_cache = None
    return new


def fit_netvlad(
    model: VPRModel, features: np.ndarray | torch.Tensor, *, max_descriptors: int = 50_000, seed: int = 1234
) -> VPRModel:
    """New model with NetVLAD centroids/assignment initialised by k-means on backbone features, i.e.
    model.features(...) outputs (N, C, h, w) or local descriptors (M, C). The same L2 normalisation as
    forward() is applied first; at most max_descriptors (random, seeded) are clustered."""
    if not isinstance(model.pool, NetVLAD):
        raise InputError(f"model {model.name!r} does not use NetVLAD pooling", field="pooling")
    f = features.detach().cpu().numpy() if isinstance(features, torch.Tensor) else np.asarray(features)
    f = f.astype(np.float32, copy=False)
    if f.ndim == 4:
        f = f.transpose(0, 2, 3, 1).reshape(-1, f.shape[1])
    if f.ndim == 2 and len(f) > max_descriptors:
        f = f[np.random.default_rng(seed).choice(len(f), max_descriptors, replace=False)]
    if f.ndim == 2 and model.config.l2_before:
        f = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    new = copy.deepcopy(model)
    new.pool.init_from_features(f, seed=seed)
    new.weights_source = f"{model.weights_source} + NetVLAD k-means init"
    return new
