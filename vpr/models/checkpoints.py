"""Reading published VPR checkpoints (and our own) into VPRModel state dicts.

Our module names: backbone.* (torchvision / efficientnet-lite names), pool.* (GeM p, NetVLAD conv/centroids),
fc.* (CosPlace-style Linear), projection.* (fitted PCA). Each published layout is a list of regex rules
from its key names to ours; a layout is detected when its rules account for every key in the file.

Layouts (after unwrapping {"model_state_dict": ...} / {"state_dict": ...} and stripping "module."):
  cosplace / eigenplaces  backbone.N.* (N = index in torchvision resnet.children(): 0 conv1, 1 bn1,
                          4..7 layer1..layer4), aggregation = [L2Norm, GeM, Flatten, Linear, L2Norm]:
                          aggregation.1.p, aggregation.3.weight/bias.
  deepvg                  deep-visual-geo-localization-benchmark: same backbone.N.* (conv4 cut: no 7);
                          GeM p at aggregation[.i]*.p, NetVLAD aggregation[.i]*.conv.weight / .centroids
                          (NetVLAD is the aggregation itself, so usually no index), optional fc at
                          aggregation.<i>.weight/bias (aggregation.1 in upstream code, aggregation.3 seen too).
  torchvision             plain torchvision ResNet (conv1, bn1, layer1..4, fc dropped): backbone only.
  efficientnet            the efficientnet-lite .pth layout (_conv_stem, _blocks.N, ..., _fc dropped): backbone only.
  vpr                     ours: {"format": "vpr-checkpoint", "version": 1, "name", "config", "model_id", "state_dict"}.
"""

from __future__ import annotations

import dataclasses
import os
import re
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from vpr.errors import CorruptFileError, InputError, NotFoundError
from vpr.models.backbones import RESNET_SPECS

FORMAT, VERSION = "vpr-checkpoint", 1
FAMILIES = ("vpr", "cosplace", "eigenplaces", "deepvg", "torchvision", "efficientnet")
BACKBONE_ONLY = ("torchvision", "efficientnet")  # these carry no pooling/fc: those keep their init
_RESNET_CHILD = {"0": "conv1", "1": "bn1", "4": "layer1", "5": "layer2", "6": "layer3", "7": "layer4"}
_WRAPPERS = ("model_state_dict", "state_dict", "model", "net")  # training checkpoints nest the weights
_PREFIXES = ("module.", "_orig_mod.")  # DataParallel / DDP, torch.compile


def _backbone_rule(m: re.Match) -> str | None:
    child = _RESNET_CHILD.get(m.group(1))
    return None if child is None else f"backbone.{child}.{m.group(2)}"


Rule = tuple[re.Pattern, Callable[[re.Match], str | None] | str | None]  # target None: drop the key
_BACKBONE_N = (re.compile(r"^backbone\.(\d+)\.(.+)$"), _backbone_rule)
_RULES: dict[str, list[Rule]] = {
    "cosplace": [
        _BACKBONE_N,
        (re.compile(r"^aggregation\.1\.p$"), "pool.p"),
        (re.compile(r"^aggregation\.3\.(weight|bias)$"), r"fc.\1"),
    ],
    "deepvg": [
        _BACKBONE_N,
        (re.compile(r"^aggregation(?:\.\d+)*\.p$"), "pool.p"),
        (re.compile(r"^aggregation(?:\.\d+)*\.conv\.weight$"), "pool.conv.weight"),
        (re.compile(r"^aggregation(?:\.\d+)*\.centroids$"), "pool.centroids"),
        (re.compile(r"^aggregation(?:\.\d+)+\.(weight|bias)$"), r"fc.\1"),
    ],
    "torchvision": [
        (re.compile(r"^(conv1|bn1|layer[1-4])\.(.+)$"), r"backbone.\1.\2"),
        (re.compile(r"^fc\.(weight|bias)$"), None),
    ],
    "efficientnet": [
        (re.compile(r"^(_conv_stem|_bn0|_blocks\.\d+|_conv_head|_bn1)\.(.+)$"), r"backbone.\1.\2"),
        (re.compile(r"^_fc\.(weight|bias)$"), None),
    ],
    "vpr": [(re.compile(r"^(.+)$"), r"\1")],
}
_RULES["eigenplaces"] = _RULES["cosplace"]  # EigenPlaces reuses CosPlace's network code verbatim
_SIGNATURE = {  # a key that must be present for auto-detection to pick the layout
    "cosplace": "aggregation.3.weight",
    "deepvg": None,
    "torchvision": "conv1.weight",
    "efficientnet": "_conv_stem.weight",
}


@dataclass
class Checkpoint:
    path: str
    family: str
    state_dict: dict[str, torch.Tensor]  # the file's own key names (unwrapped, prefixes stripped)
    name: str | None = None  # vpr format only
    config: dict | None = None
    model_id: str | None = None
    extra: dict = field(default_factory=dict)


def map_state_dict(sd: dict[str, torch.Tensor], family: str) -> tuple[dict[str, tuple[str, torch.Tensor]], list[str]]:
    """Return ({our_key: (file_key, tensor)}, [file keys no rule accounts for]). Dropped keys appear in neither."""
    mapped: dict[str, tuple[str, torch.Tensor]] = {}
    unmapped: list[str] = []
    for key, tensor in sd.items():
        matched = False
        for pattern, target in _RULES[family]:
            m = pattern.match(key)
            if m is None:
                continue
            if callable(target):
                new = target(m)
                if new is None:  # e.g. backbone.2.* (relu has no tensors): not a key this rule knows
                    continue
            else:
                new = None if target is None else m.expand(target)
            matched = True
            if new is not None:
                if new in mapped:
                    raise CorruptFileError(f"keys '{mapped[new][0]}' and '{key}' both map to '{new}'", field=key)
                mapped[new] = (key, tensor)
            break
        if not matched:
            unmapped.append(key)
    return mapped, unmapped


def detect_family(sd: dict[str, torch.Tensor]) -> str | None:
    for family in ("cosplace", "deepvg", "torchvision", "efficientnet"):
        sig = _SIGNATURE[family]
        if sig is not None and sig not in sd:
            continue
        mapped, unmapped = map_state_dict(sd, family)
        if mapped and not unmapped:
            return family
    return None


def _unwrap(obj: object) -> tuple[dict, dict]:
    extra = {}
    while isinstance(obj, dict):
        inner = next((k for k in _WRAPPERS if isinstance(obj.get(k), dict)), None)
        if inner is None:
            break
        extra.update({k: v for k, v in obj.items() if k != inner and not isinstance(v, dict)})
        obj = obj[inner]
    if not isinstance(obj, dict) or not obj or not all(isinstance(k, str) for k in obj):
        raise CorruptFileError(f"not a state dict (found {type(obj).__name__})")
    for prefix in _PREFIXES:
        if all(k.startswith(prefix) for k in obj):
            obj = {k[len(prefix) :]: v for k, v in obj.items()}
    bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CorruptFileError(f"state dict entries are not tensors: {bad[:5]}")
    return obj, extra


def _torch_load(path: Path) -> object:
    if not path.exists():
        raise NotFoundError("checkpoint file not found", source=str(path))
    if path.is_dir():
        raise InputError("checkpoint path is a directory, expected a file", source=str(path))
    try:  # weights_only: never execute pickled code from a downloaded file
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # zip/pickle errors, or objects weights_only refuses (e.g. argparse.Namespace)
        raise CorruptFileError(
            f"cannot read checkpoint ({type(exc).__name__}: {str(exc)[:200]})", source=str(path)
        ) from exc


def read_checkpoint(path: str | Path, family: str | None = None) -> Checkpoint:
    """Load a checkpoint file and identify (or check) its layout family."""
    path = Path(path)
    if family is not None and family not in FAMILIES:
        raise InputError(f"unknown checkpoint family {family!r}; allowed: {', '.join(FAMILIES)}", field="family")
    obj = _torch_load(path)
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        if family not in (None, "vpr"):
            raise CorruptFileError(f"this is a vpr checkpoint, not {family!r}", source=str(path))
        version = obj.get("version")
        if not isinstance(version, int) or version > VERSION:
            raise CorruptFileError(
                f"unsupported vpr checkpoint version {version!r} (this code reads <= {VERSION})",
                source=str(path),
                field="version",
            )
        if not isinstance(obj.get("config"), dict) or not isinstance(obj.get("state_dict"), dict):
            raise CorruptFileError("vpr checkpoint lacks 'config' or 'state_dict'", source=str(path))
        sd, _ = _unwrap(obj["state_dict"])
        return Checkpoint(
            str(path),
            "vpr",
            sd,
            obj.get("name"),
            obj["config"],
            obj.get("model_id"),
            extra={"model_code_version": obj.get("model_code_version"), "provenance": obj.get("provenance")},
        )
    if family == "vpr":
        raise CorruptFileError("not a vpr checkpoint (no 'format': 'vpr-checkpoint')", source=str(path))
    try:
        sd, extra = _unwrap(obj)
    except CorruptFileError as exc:
        raise CorruptFileError(exc.message, source=str(path)) from None
    if family is None:
        family = detect_family(sd)
        if family is None:
            best = min(_SIGNATURE, key=lambda f: len(map_state_dict(sd, f)[1]))
            unexpected = map_state_dict(sd, best)[1][:5]
            raise CorruptFileError(
                f"unknown checkpoint layout (known: {', '.join(FAMILIES)}); unexpected keys: {unexpected}",
                source=str(path),
            )
    else:
        unexpected = map_state_dict(sd, family)[1]
        if unexpected:
            raise CorruptFileError(f"not a {family!r} checkpoint; unexpected keys: {unexpected[:5]}", source=str(path))
    return Checkpoint(str(path), family, sd, extra=extra)


def guess_backbone(keys: Sequence[str]) -> str:
    """Best-effort description of the network a mapped state dict holds (for error messages)."""
    keys = list(keys)
    if any(k.startswith("backbone._conv_stem") for k in keys):
        return "lite0"
    blocks = [{m.group(1) for k in keys if (m := re.match(rf"^backbone\.layer{i}\.(\d+)\.", k))} for i in (1, 2, 3, 4)]
    if not blocks[0]:
        return "unknown backbone"
    bottleneck = any(".conv3." in k for k in keys)
    counts = tuple(len(b) for b in blocks)
    depth = next(
        (d for d, (kind, c) in RESNET_SPECS.items() if (kind == "bottleneck") == bottleneck and c[:3] == counts[:3]),
        None,
    )
    name = f"resnet{depth}" if depth else f"resnet ({'bottleneck' if bottleneck else 'basic'} {counts})"
    return name + (" cut after layer3" if not blocks[3] else "")


def apply_checkpoint(
    model: torch.nn.Module, ckpt: Checkpoint, *, model_name: str = "model", suggest: Sequence[str] = ()
) -> None:
    """Copy the checkpoint's tensors into `model` (strictly: every model tensor must be provided, except
    BatchNorm num_batches_tracked and, for backbone-only layouts, everything outside the backbone)."""
    target = model.state_dict()
    mapped, unmapped = map_state_dict(ckpt.state_dict, ckpt.family)
    src = ckpt.path
    hint = f"; the file holds {guess_backbone(mapped)}" + (f"; try model {', '.join(suggest)}" if suggest else "")
    if unmapped:
        raise CorruptFileError(f"not a {ckpt.family!r} checkpoint; unexpected keys: {unmapped[:5]}", source=src)
    backbone_only = ckpt.family in BACKBONE_ONLY
    unexpected = [f for k, (f, _) in mapped.items() if k not in target]
    if unexpected and not backbone_only:
        raise CorruptFileError(
            f"{ckpt.family} checkpoint does not fit model '{model_name}': unexpected keys {unexpected[:5]}{hint}",
            source=src,
        )
    mapped = {k: v for k, v in mapped.items() if k in target}  # backbone-only: drop layers cut away here
    missing = [
        k
        for k in target
        if k not in mapped
        and not k.endswith("num_batches_tracked")
        and not (backbone_only and not k.startswith("backbone."))
    ]
    if missing:
        raise CorruptFileError(
            f"{ckpt.family} checkpoint does not fit model '{model_name}': missing keys {missing[:5]}{hint}", source=src
        )
    new_state = dict(target)
    for key, (file_key, tensor) in mapped.items():
        if tuple(tensor.shape) != tuple(target[key].shape):
            fix = {
                "fc.weight": f" (pass fc_dim={tensor.shape[0]})" if tensor.ndim == 2 else "",
                "pool.centroids": f" (pass netvlad_clusters={tensor.shape[0]})" if tensor.ndim == 2 else "",
            }.get(key, "")
            raise CorruptFileError(
                f"shape mismatch for '{file_key}': file has {tuple(tensor.shape)}, model "
                f"'{model_name}' expects {tuple(target[key].shape)} at '{key}'{fix}",
                source=src,
                field=file_key,
            )
        new_state[key] = tensor.to(target[key].dtype)
    model.load_state_dict(new_state, strict=True)


def save_checkpoint(model, path: str | Path, provenance: dict | None = None) -> Path:
    """Write {"format": "vpr-checkpoint", "version": 1, name, config, model_id, model_code_version,
    state_dict[, provenance]} atomically (temp file + rename), so a reader never sees half a file.
    `provenance`: what made the weights (a training run's data, seed, code commit, settings)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "name": model.name,
        "config": dataclasses.asdict(model.config),
        "model_id": model.model_id,
        "model_code_version": getattr(model, "code_version", None),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }
    if provenance is not None:
        payload["provenance"] = provenance
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
