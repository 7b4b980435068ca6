"""Local features: one image's unit cell descriptors and their storage, made from a block's activations."""

from __future__ import annotations

import dataclasses
import io
import zipfile
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from vpr.errors import CorruptFileError, InputError


@dataclass
class LocalFeatures:
    """One image's local features: unit descriptors (n, C) and cell centres (n, 2) as (x, y) in cells."""

    descriptors: np.ndarray  # int8 (×127) or float16
    xy: np.ndarray  # uint16 cell indices (x, y); centres are +0.5
    grid: tuple[int, int]  # feature map (h, w)
    stride: int  # input pixels per cell at the extraction size
    levels: tuple = ()  # LocalFeatures at the settings' extra_scales, in their order

    @property
    def count(self) -> int:
        return int(len(self.descriptors))

    @property
    def nbytes(self) -> int:
        return int(self.descriptors.nbytes + self.xy.nbytes + sum(level.nbytes for level in self.levels))

    def float_descriptors(self) -> torch.Tensor:
        d = torch.from_numpy(np.ascontiguousarray(self.descriptors)).float()
        return F.normalize(d, dim=1) if self.descriptors.dtype == np.int8 else d

    def points(self) -> torch.Tensor:
        return torch.from_numpy(self.xy.astype(np.float32)) + 0.5

    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        arrays = {
            "descriptors": self.descriptors,
            "xy": self.xy,
            "meta": np.array([self.grid[0], self.grid[1], self.stride], np.int32),
        }
        for i, level in enumerate(self.levels, start=1):
            arrays.update(
                {
                    f"descriptors{i}": level.descriptors,
                    f"xy{i}": level.xy,
                    f"meta{i}": np.array([level.grid[0], level.grid[1], level.stride], np.int32),
                }
            )
        np.savez_compressed(buffer, **arrays)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, source: str = "<bytes>") -> LocalFeatures:
        try:
            with np.load(io.BytesIO(data)) as z:

                def one(suffix=""):
                    meta = z[f"meta{suffix}"]
                    return cls(z[f"descriptors{suffix}"], z[f"xy{suffix}"], (int(meta[0]), int(meta[1])), int(meta[2]))

                count = sum(1 for name in z.files if name.startswith("meta")) - 1
                return dataclasses.replace(one(), levels=tuple(one(str(i)) for i in range(1, count + 1)))
        # IndexError, TypeError: a readable archive whose arrays have the wrong shape or kind
        except (OSError, ValueError, KeyError, IndexError, TypeError, zipfile.BadZipFile) as error:
            raise CorruptFileError(f"cannot read local features ({error})", source=source) from None


def features_from_map(
    fmap: torch.Tensor,
    stride: int,
    max_keypoints: int | None = None,
    storage: str = "int8",
    transform: str | None = None,
) -> LocalFeatures:
    """(C, h, w) activations -> LocalFeatures (strongest cells by norm, L2-normalised, quantised)."""
    C, h, w = fmap.shape
    flat = fmap.reshape(C, h * w).T.float()
    norm = flat.norm(dim=1)
    if max_keypoints and max_keypoints < h * w:
        index = torch.topk(norm, max_keypoints).indices.sort().values
    else:
        index = torch.arange(h * w)
    if transform in ("center", "center_sqrt"):
        flat = flat - flat.mean(0, keepdim=True)
    if transform in ("sqrt", "center_sqrt"):
        flat = flat.sign() * flat.abs().sqrt()
    unit = F.normalize(flat[index], dim=1)
    if storage == "int8":
        descriptors = torch.round(unit * 127.0).clamp(-127, 127).to(torch.int8).numpy()
    else:
        descriptors = unit.half().numpy()
    xy = torch.stack([index % w, index // w], 1).numpy().astype(np.uint16)
    return LocalFeatures(descriptors, xy, (h, w), stride)


def normalize_illumination(pixels: np.ndarray, method: str | None) -> np.ndarray:
    """Query-side night normalisation: CLAHE on the LAB lightness, or a gamma mapping mean grey to 0.45."""
    if method is None:
        return pixels
    if method == "clahe":
        lab = cv2.cvtColor(np.ascontiguousarray(pixels), cv2.COLOR_RGB2LAB)
        lab[..., 0] = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(lab[..., 0])
        return cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)
    if method == "gamma":
        mean = max(float(pixels.mean()) / 255.0, 1e-3)
        gamma = np.log(0.45) / np.log(mean)
        table = np.clip(255.0 * (np.arange(256) / 255.0) ** gamma + 0.5, 0, 255).astype(np.uint8)
        return table[pixels]
    raise InputError(f"unknown illumination normalisation {method!r}", field="illumination")
