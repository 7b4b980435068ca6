"""Local features: one image's unit cell descriptors and their storage, made from a block's activations."""

from __future__ import annotations

import dataclasses
import io
import struct
import zipfile
import zlib
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from vpr.errors import CorruptFileError, InputError

PACKED_MAGIC = b"VLF1"  # the packed format of compact local features (LocalFeatures._to_packed)
PACKED_KINDS = ("int8", "float16", "uint8")  # descriptor dtypes; uint8: binary codes, 8 sign bits a byte


@dataclass
class LocalFeatures:
    """One image's local features: unit descriptors (n, C) and cell centres (n, 2) as (x, y) in cells."""

    descriptors: np.ndarray  # int8 (×127), float16, or uint8 sign bits packed 8 a byte ("binary")
    xy: np.ndarray  # uint16 cell indices (x, y), in row-major cell order; centres are +0.5
    grid: tuple[int, int]  # feature map (h, w)
    stride: int  # input pixels per cell at the extraction size
    levels: tuple = ()  # LocalFeatures at the settings' extra_scales, in their order

    @property
    def count(self) -> int:
        return int(len(self.descriptors))

    @property
    def dims(self) -> int:
        """Descriptor dimensions (a binary code's bits)."""
        width = int(self.descriptors.shape[1]) if self.descriptors.ndim == 2 else 0
        return width * 8 if self.descriptors.dtype == np.uint8 else width

    @property
    def nbytes(self) -> int:
        return int(self.descriptors.nbytes + self.xy.nbytes + sum(level.nbytes for level in self.levels))

    def float_descriptors(self) -> torch.Tensor:
        if self.descriptors.dtype == np.uint8:  # sign bits: ±1 / sqrt(bits), so a dot product is 1 − 2 × Hamming / bits
            signs = np.unpackbits(self.descriptors, axis=1).astype(np.float32) * 2.0 - 1.0
            return torch.from_numpy(signs) / float(np.sqrt(max(signs.shape[1], 1)))
        d = torch.from_numpy(np.ascontiguousarray(self.descriptors)).float()
        return F.normalize(d, dim=1) if self.descriptors.dtype == np.int8 else d

    def points(self) -> torch.Tensor:
        return torch.from_numpy(self.xy.astype(np.float32)) + 0.5

    def cell_index(self) -> np.ndarray:
        """Row-major grid index of each cell."""
        return self.xy[:, 1].astype(np.int64) * self.grid[1] + self.xy[:, 0].astype(np.int64)

    @property
    def compact(self) -> bool:
        """A subset of the grid's cells or binary codes, at some scale: written in the packed format."""
        return any(f.count < f.grid[0] * f.grid[1] or f.descriptors.dtype == np.uint8 for f in (self, *self.levels))

    def to_bytes(self) -> bytes:
        """npz (descriptors, xy, meta per scale) for full maps, the format of the full-size settings;
        compact features (`compact`) in the packed format (_to_packed), which spends no per-array headers
        and no coordinates."""
        if self.compact:
            return self._to_packed()
        buffer = io.BytesIO()
        arrays = {"descriptors": self.descriptors, "xy": self.xy, "meta": np.array([*self.grid, self.stride], np.int32)}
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

    def _to_packed(self) -> bytes:
        """PACKED_MAGIC, the number of scales (uint8), per scale a header (h, w, stride, cells, descriptor
        width in bytes: uint16; kind: uint8, PACKED_KINDS), then one zlib stream of, per scale, the grid's
        bit mask of the kept cells (h × w bits, row-major; cells in that order) and the descriptors."""
        scales = (self, *self.levels)
        header = [PACKED_MAGIC, struct.pack("<B", len(scales))]
        body = []
        for f in scales:
            h, w = f.grid
            index = f.cell_index()
            if len(index) > 1 and not bool(np.all(np.diff(index) > 0)):
                raise InputError("packed local features need their cells in row-major order", field="xy")
            mask = np.zeros(h * w, bool)
            mask[index] = True
            descriptors = np.ascontiguousarray(f.descriptors)
            width = descriptors.shape[1] * descriptors.itemsize if descriptors.ndim == 2 else 0
            header.append(
                struct.pack("<HHHHHB", h, w, f.stride, f.count, width, PACKED_KINDS.index(descriptors.dtype.name))
            )
            body += [np.packbits(mask).tobytes(), descriptors.tobytes()]
        return b"".join(header) + zlib.compress(b"".join(body), 9)

    @classmethod
    def _from_packed(cls, data: bytes) -> LocalFeatures:
        (count,) = struct.unpack_from("<B", data, len(PACKED_MAGIC))
        offset = len(PACKED_MAGIC) + 1
        headers = []
        for _ in range(count):
            headers.append(struct.unpack_from("<HHHHHB", data, offset))
            offset += struct.calcsize("<HHHHHB")
        stream = zlib.decompressobj()
        body = stream.decompress(data[offset:])
        if not stream.eof or stream.unused_data:
            raise ValueError("a truncated or extended stream")
        scales, at = [], 0
        for h, w, stride, n, width, kind in headers:
            mask_bytes = (h * w + 7) // 8
            index = np.flatnonzero(np.unpackbits(np.frombuffer(body, np.uint8, mask_bytes, at), count=h * w))
            at += mask_bytes
            dtype = np.dtype(PACKED_KINDS[kind])
            descriptors = np.frombuffer(body, dtype, n * width // dtype.itemsize, at).reshape(n, -1).copy()
            at += n * width
            if len(index) != n:
                raise ValueError(f"{n} descriptors but {len(index)} cells")
            xy = np.stack([index % w, index // w], 1).astype(np.uint16)
            scales.append(cls(descriptors, xy, (h, w), stride))
        if at != len(body):
            raise ValueError("trailing bytes")
        return dataclasses.replace(scales[0], levels=tuple(scales[1:]))

    @classmethod
    def from_bytes(cls, data: bytes, source: str = "<bytes>") -> LocalFeatures:
        try:
            if data[: len(PACKED_MAGIC)] == PACKED_MAGIC:
                return cls._from_packed(data)
            with np.load(io.BytesIO(data)) as z:

                def one(suffix=""):
                    meta = z[f"meta{suffix}"]
                    return cls(z[f"descriptors{suffix}"], z[f"xy{suffix}"], (int(meta[0]), int(meta[1])), int(meta[2]))

                count = sum(1 for name in z.files if name.startswith("meta")) - 1
                return dataclasses.replace(one(), levels=tuple(one(str(i)) for i in range(1, count + 1)))
        # IndexError, TypeError: a readable archive whose arrays have the wrong shape or kind; struct.error,
        # zlib.error: a truncated or damaged packed file
        except (
            OSError,
            ValueError,
            KeyError,
            IndexError,
            TypeError,
            zipfile.BadZipFile,
            struct.error,
            zlib.error,
        ) as error:
            raise CorruptFileError(f"cannot read local features ({error})", source=source) from None


def features_from_map(
    fmap: torch.Tensor,
    stride: int,
    max_keypoints: int | None = None,
    storage: str = "int8",
    transform: str | None = None,
    projection: tuple[np.ndarray, np.ndarray] | None = None,
    keypoint_score: str = "norm",
) -> LocalFeatures:
    """(C, h, w) activations -> LocalFeatures (strongest cells by norm, L2-normalised, optionally projected
    onto `projection` = (mean (C,), components (k, C)) and L2-normalised again, then quantised: int8
    (× 127), float16, or "binary" (the signs, packed 8 a byte)."""
    C, h, w = fmap.shape
    flat = fmap.reshape(C, h * w).T.float()
    norm = flat.norm(dim=1)
    if transform in ("center", "center_sqrt"):
        flat = flat - flat.mean(0, keepdim=True)
    if keypoint_score == "centred":  # distance from the image's mean cell, not the activation norm
        norm = (flat if transform in ("center", "center_sqrt") else flat - flat.mean(0, keepdim=True)).norm(dim=1)
    if max_keypoints and max_keypoints < h * w:
        index = torch.topk(norm, max_keypoints).indices.sort().values
    else:
        index = torch.arange(h * w)
    if transform in ("sqrt", "center_sqrt"):
        flat = flat.sign() * flat.abs().sqrt()
    unit = F.normalize(flat[index], dim=1)
    if projection is not None:
        mean, components = (torch.from_numpy(np.asarray(a, np.float32)) for a in projection)
        unit = F.normalize((unit - mean) @ components.T, dim=1)
    if storage == "int8":
        descriptors = torch.round(unit * 127.0).clamp(-127, 127).to(torch.int8).numpy()
    elif storage == "binary":
        descriptors = np.packbits((unit > 0).numpy(), axis=1)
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
