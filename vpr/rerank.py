"""Re-ranking of global candidates by spatial verification on the backbone's own feature maps.

    from vpr.rerank import LocalFeatureExtractor, rerank
    extractor = LocalFeatureExtractor(model)                  # block 10 of the global model's Lite0
    query = extractor.extract([query_pixels])[0]              # LocalFeatures
    gallery = [extractor.extract([p])[0] for p in candidates] # or LocalFeatureCache(...).get_many(...)
    result = rerank(query, gallery, global_distances)         # RerankResult: order, scores, inliers

How it works (all of it batched in torch over the K candidates, no per-candidate Python loop):
1. Local features = an intermediate Lite0 block's activations (block 10: 112 channels, stride 16),
   one per feature-map cell, L2-normalised (MULTI_SCALE_SETTINGS also centre them: minus the image's
   mean cell); optionally only the `max_keypoints` strongest cells (by the activation norm). At 512 px;
   MULTI_SCALE_SETTINGS, what the cluster serves with its multi-scale 320+512 descriptor, add 320 px
   (`extra_scales`, kept as the LocalFeatures' `levels`), each scale verified on its own and their
   inliers added. Stored as int8
   (unit vectors × 127) plus the cell coordinates.
2. Matches = mutual nearest neighbours between the query's cells and each candidate's cells (cosine).
3. Geometry = RANSAC over all K candidates at once: `hypotheses` minimal samples per candidate drawn from
   its matches (weighted by match similarity), a model per sample from a batched linear solve (homography:
   4 points, affine: 3, fundamental: 8 with f33 = 1), inliers counted for every sample in one tensor op,
   the best model refined by weighted least squares on its inliers (LO-RANSAC), inliers counted again.
4. Score = inliers + fusion_weight × global cosine similarity; candidates are re-sorted by it.

When the extractor's resolutions are among the global descriptor's input sizes (the model's input size,
or a vpr.multiscale.MultiScaleModel's long sides: MULTI_SCALE_SETTINGS take local features at 512 and
320 px from the two passes of the multi-scale 320+512 descriptor) and its block lies on the global model's
path, the query's local features are a by-product of the global forward passes (`embed_with_local_features`),
so a re-ranked search costs no extra forward pass (vpr.forward: in ONNX Runtime the export outputs the
block's map beside the descriptor). With the single-scale 320 model, SINGLE_SCALE_SETTINGS' 512 px features
take a second, partial pass (to block 10 at 512 px). `settings_for` picks the frozen settings by the
global descriptor's scales.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import threading
import zipfile
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vpr.errors import CorruptFileError, InputError

GEOMETRIES = ("homography", "affine", "fundamental", "none")
ILLUMINATIONS = (None, "clahe", "gamma")
STORAGE_DTYPES = ("int8", "float16")
TRANSFORMS = (None, "center", "sqrt", "center_sqrt")
LOCAL_CODE_VERSION = 1  # hashed into settings ids: bump when extraction semantics change


@dataclass(frozen=True)
class RerankSettings:
    """Everything that changes local features (first block) or scores (second block)."""
    # extraction (part of the cache key)
    block: int = 10                    # Lite0 MBConv block whose output is used (10: 112 ch, stride 16)
    long_side: int = 512               # input long side for local features (512: the second pass of the
                                       # multi-scale 320+512 global descriptor, vpr.multiscale; with a
                                       # single-scale 320 model it takes a second, partial pass)
    max_keypoints: int | None = None   # keep the N cells with the largest activation norm (None: all)
    storage: str = "int8"              # "int8" (unit vectors × 127) or "float16"
    transform: str | None = "center"   # before L2: None | "center" (minus the image's mean cell) | "sqrt"
                                       # (signed square root) | "center_sqrt"
    illumination: str | None = None    # query-side only: None | "clahe" | "gamma" (not in the cache key)
    # verification and scoring
    geometry: str = "fundamental"
    threshold: float = 0.7             # inlier threshold in feature-map cells (Sampson for F)
    hypotheses: int = 512              # RANSAC samples per candidate
    refine_steps: int = 2              # least-squares refits on the inliers of the best sample
    min_matches: int = 8               # fewer mutual matches than this: 0 inliers
    min_similarity: float = 0.0        # mutual matches below this cosine are dropped
    max_matches: int = 128             # at most this many (most similar) mutual matches per candidate
    preemptive: int = 32               # samples pre-scored on this many matches; the best this many kept (0: off)
    fusion_weight: float = 1.0         # score = inliers + fusion_weight * global cosine similarity
    seed: int = 0                      # RANSAC sampling seed (deterministic results)
    # further scales (part of the cache key): local features also at these long sides, verified on their
    # own (same block, transform, geometry; threshold `extra_threshold` cells) and their inliers added.
    # (320,): the 320 pass of the global descriptor; two scales are steadier than one.
    extra_scales: tuple[int, ...] = (320,)
    extra_threshold: float = 0.4

    def __post_init__(self):
        if self.geometry not in GEOMETRIES:
            raise InputError(f"geometry must be one of {GEOMETRIES}, got {self.geometry!r}", field="geometry")
        if self.illumination not in ILLUMINATIONS:
            raise InputError(f"illumination must be one of {ILLUMINATIONS}, got {self.illumination!r}",
                             field="illumination")
        if self.transform not in TRANSFORMS:
            raise InputError(f"transform must be one of {TRANSFORMS}, got {self.transform!r}", field="transform")
        if self.storage not in STORAGE_DTYPES:
            raise InputError(f"storage must be one of {STORAGE_DTYPES}, got {self.storage!r}", field="storage")
        if self.long_side < 32:
            raise InputError(f"long_side must be >= 32, got {self.long_side}", field="long_side")
        if self.max_keypoints is not None and self.max_keypoints < 8:
            raise InputError(f"max_keypoints must be None or >= 8, got {self.max_keypoints}", field="max_keypoints")
        if self.hypotheses < 1 or self.threshold <= 0:
            raise InputError("hypotheses must be >= 1 and threshold > 0", field="hypotheses")
        extra = tuple(dict.fromkeys(int(x) for x in self.extra_scales if int(x) != self.long_side))
        object.__setattr__(self, "extra_scales", extra)  # the main scale and repeats dropped
        if any(x < 32 for x in extra) or self.extra_threshold <= 0:
            raise InputError(f"extra_scales must be long sides >= 32 and extra_threshold > 0, got {extra}, "
                             f"{self.extra_threshold}", field="extra_scales")

    def levels(self) -> list[RerankSettings]:
        """One single-scale settings per scale: these, then one per extra scale."""
        return [dataclasses.replace(self, extra_scales=())] + [
            dataclasses.replace(self, long_side=side, threshold=self.extra_threshold, extra_scales=())
            for side in self.extra_scales]

    def extraction_dict(self) -> dict:
        out = {"block": self.block, "long_side": self.long_side, "max_keypoints": self.max_keypoints,
               "storage": self.storage, "transform": self.transform}
        if self.extra_scales:
            out["extra_scales"] = list(self.extra_scales)
        return out

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# Frozen, chosen on Gardens Point day_left → night_right ONLY; the same settings are then used for every
# other pair and benchmark, and nothing is trained.
# - MULTI_SCALE_SETTINGS (the class defaults), what the cluster serves: chosen with bench/tune_rerank_gp.py
#   sweeps for the multi-scale 320+512 global descriptor (vpr.multiscale.DEFAULT_LONG_SIDES): R@1 0.930
#   on that pair.
# - SINGLE_SCALE_SETTINGS, for a single-scale 320 descriptor: the bench's ablation on that same pair gave
#   these (local features at 512 px, 0.7 cells) the same R@1 as MULTI_SCALE_SETTINGS (0.900 both) at about
#   50 ms less per query, since centring and the 320 level added nothing there.
MULTI_SCALE_SETTINGS = RerankSettings()
SINGLE_SCALE_SETTINGS = RerankSettings(transform=None, extra_scales=())
# The settings before that choice (local features from the 320 global pass, no centring, 0.4 cells):
# the ablation's re-ranking baseline.
PREVIOUS_SETTINGS = RerankSettings(long_side=320, transform=None, threshold=0.4, extra_scales=())


def settings_for(long_sides: Sequence[int]) -> RerankSettings:
    """The frozen settings for a global descriptor at these long sides: MULTI_SCALE_SETTINGS when its passes
    include both of their scales (the local features then cost no pass of their own), else
    SINGLE_SCALE_SETTINGS."""
    wanted = (MULTI_SCALE_SETTINGS.long_side, *MULTI_SCALE_SETTINGS.extra_scales)
    return MULTI_SCALE_SETTINGS if all(side in tuple(long_sides) for side in wanted) else SINGLE_SCALE_SETTINGS


def global_sides(model) -> tuple[int, ...]:
    """The long sides of a model's global descriptor: a MultiScaleModel's long_sides, or its input size."""
    return tuple(getattr(model, "long_sides", None) or (model.input_long_side,))


# ---- local features -----------------------------------------------------------------------------
@dataclass
class LocalFeatures:
    """One image's local features: unit descriptors (n, C) and cell centres (n, 2) as (x, y) in cells."""
    descriptors: np.ndarray   # int8 (×127) or float16
    xy: np.ndarray            # uint16 cell indices (x, y); centres are +0.5
    grid: tuple[int, int]     # feature map (h, w)
    stride: int               # input pixels per cell at the extraction size
    levels: tuple = ()        # LocalFeatures at the settings' extra_scales, in their order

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
        arrays = {"descriptors": self.descriptors, "xy": self.xy,
                  "meta": np.array([self.grid[0], self.grid[1], self.stride], np.int32)}
        for i, level in enumerate(self.levels, start=1):
            arrays.update({f"descriptors{i}": level.descriptors, f"xy{i}": level.xy,
                           f"meta{i}": np.array([level.grid[0], level.grid[1], level.stride], np.int32)})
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
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as error:
            raise CorruptFileError(f"cannot read local features ({error})", source=source) from None


def features_from_map(fmap: torch.Tensor, stride: int, max_keypoints: int | None = None,
                      storage: str = "int8", transform: str | None = None) -> LocalFeatures:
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
        import cv2
        lab = cv2.cvtColor(np.ascontiguousarray(pixels), cv2.COLOR_RGB2LAB)
        lab[..., 0] = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(lab[..., 0])
        return cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)
    if method == "gamma":
        mean = max(float(pixels.mean()) / 255.0, 1e-3)
        gamma = np.log(0.45) / np.log(mean)
        table = np.clip(255.0 * (np.arange(256) / 255.0) ** gamma + 0.5, 0, 255).astype(np.uint8)
        return table[pixels]
    raise InputError(f"unknown illumination normalisation {method!r}", field="illumination")


class LocalFeatureExtractor:
    """Local features from a Lite0 VPRModel's intermediate block (the global model's own weights).

    `model` is the global VPRModel (its backbone's first `block + 1` blocks are reused, not copied).
    `settings_id` names everything that changes the stored features: the model id, the block, the
    resolution, the keypoint budget and the storage type; caches are keyed by it.
    """

    def __init__(self, model, settings: RerankSettings | None = None):
        settings = settings or settings_for(global_sides(model))
        backbone = model.backbone
        if not hasattr(backbone, "_blocks"):
            raise InputError("local features need a Lite0 backbone (its MBConv blocks)", field="model")
        if not 0 <= settings.block < len(backbone._blocks):
            raise InputError(f"block {settings.block} is not in the model's {len(backbone._blocks)} blocks",
                             field="block")
        self.model, self.settings = model.eval(), settings
        from vpr.multiscale import MultiScaleModel
        # The global descriptor's model as a MultiScaleModel (a plain VPRModel: its own input size, in eager
        # torch), whose `forward` is the engine that runs its passes.
        self.global_model = model if isinstance(model, MultiScaleModel) else \
            MultiScaleModel(model, (model.input_long_side,))
        self.stride = 2
        for b in list(backbone._blocks)[:settings.block + 1]:
            s = b._block_args.stride
            self.stride *= s[0] if isinstance(s, (list, tuple)) else s
        self.channels = backbone._blocks[settings.block]._block_args.output_filters
        self.levels = [LocalFeatureExtractor(model, level) for level in settings.levels()[1:]]
        payload = json.dumps({"v": LOCAL_CODE_VERSION, "model": model.model_id, **settings.extraction_dict()},
                             sort_keys=True)
        self.settings_id = (f"b{settings.block}-{settings.long_side}-{settings.max_keypoints or 'all'}-"
                            f"{settings.storage}-{hashlib.sha256(payload.encode()).hexdigest()[:12]}")
        self.images_extracted = 0

    @property
    def global_sides(self) -> tuple[int, ...]:
        """The long sides of the global descriptor: (input_long_side,), or a MultiScaleModel's long_sides."""
        return global_sides(self.model)

    @property
    def shares_global_pass(self) -> bool:
        """True when the query's local features can be captured during the global forward pass (one of
        the global descriptor's passes runs at each of the local features' resolutions, and its engine can
        return the block's map: eager torch always, an ONNX export only for the block it outputs)."""
        if not self.global_model.forward.captures(self.settings.block):
            return False
        return all(side in self.global_sides for side in (self.settings.long_side, *self.settings.extra_scales))

    def prepare(self, pixels: np.ndarray, query: bool = False) -> np.ndarray:
        from vpr.images import resize_long_side
        if query:
            pixels = normalize_illumination(pixels, self.settings.illumination)
        return resize_long_side(pixels, self.settings.long_side)

    @torch.inference_mode()
    def feature_maps(self, batch: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 at the extraction size -> block activations (N, C, h, w). On a model whose
        passes run in ONNX Runtime (a MultiScaleModel with an OnnxForward exporting this block), a whole
        pass there: at 512 px, 1 thread, it took 45 ms per image against 162 ms for eager torch's partial
        pass to block 10 (that one pays only where the engine is torch)."""
        forward = self.global_model.forward
        if getattr(forward, "local_block", None) == self.settings.block:
            return forward(np.ascontiguousarray(batch), self.settings.block)[1]
        bb = self.model.backbone
        x = self.model.preprocess(torch.from_numpy(np.array(batch, copy=True)).permute(0, 3, 1, 2).contiguous())
        x = bb._swish(bb._bn0(bb._conv_stem(x)))
        for block in list(bb._blocks)[:self.settings.block + 1]:
            x = block(x)
        return x

    def from_map(self, fmap: torch.Tensor) -> LocalFeatures:
        s = self.settings
        return features_from_map(fmap, self.stride, s.max_keypoints, s.storage, s.transform)

    def extract(self, images: Sequence[np.ndarray], query: bool = False) -> list[LocalFeatures]:
        """H×W×3 uint8 images (any sizes) -> LocalFeatures (with their extra scales' levels), one forward
        pass per image shape group and scale."""
        out = self._extract_one_scale(images, query)
        if self.levels:
            per_level = [level._extract_one_scale(images, query) for level in self.levels]
            out = [dataclasses.replace(f, levels=tuple(lv[i] for lv in per_level)) for i, f in enumerate(out)]
        return out

    def _extract_one_scale(self, images: Sequence[np.ndarray], query: bool = False) -> list[LocalFeatures]:
        prepared = [self.prepare(image, query) for image in images]
        out: list[LocalFeatures | None] = [None] * len(prepared)
        groups: dict[tuple, list[int]] = {}
        for i, image in enumerate(prepared):
            groups.setdefault(image.shape, []).append(i)
        for indices in groups.values():
            for start in range(0, len(indices), 8):
                chunk = indices[start:start + 8]
                maps = self.feature_maps(np.stack([prepared[i] for i in chunk]))
                for i, fmap in zip(chunk, maps):
                    out[i] = self.from_map(fmap)
                self.images_extracted += len(chunk)
        return out  # type: ignore[return-value]

    def extract_files(self, paths: Sequence[str | Path]) -> list[LocalFeatures]:
        from vpr.images import decode_image
        return [self.extract([decode_image(p).pixels])[0] for p in paths]

    @torch.inference_mode()
    def embed_with_local_features(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, list[LocalFeatures]]:
        """Global descriptors and query local features, the block's output captured by a hook during the
        global pass at each local scale (shares_global_pass): no extra forward pass. With a multi-scale
        model (vpr.multiscale.MultiScaleModel) the global descriptor is its multi-scale one. Scales the
        global passes do not cover, and all of them with query illumination normalisation (which must
        not change the global descriptor), take their own partial pass."""
        normalising = self.settings.illumination is not None
        sides = [self.settings.long_side, *self.settings.extra_scales]
        extractors = [self, *self.levels]
        model = self.global_model
        capturing = not normalising and model.forward.captures(self.settings.block)
        captured_sides = [x for x in sides if x in self.global_sides] if capturing else []
        descriptors, local = [], []
        for image in images:
            d, maps = model.embed_image(image, self.settings.block, captured_sides)
            descriptors.append(d.numpy())
            parts = []
            for side, extractor in zip(sides, extractors):
                if side in maps:
                    parts.append(extractor.from_map(maps[side]))
                    extractor.images_extracted += 1
                else:
                    parts.append(extractor._extract_one_scale([image], query=True)[0])
            local.append(dataclasses.replace(parts[0], levels=tuple(parts[1:])))
        return np.stack(descriptors), local


class LocalFeatureCache:
    """Gallery local features on disk: <root>/<settings_id>/<2 hex>/<sha1(item key)>.npz (compressed).

    Keyed by item key (the gallery's stable item identity, shared by all its versions, as descriptors
    are) and by the extractor's settings id (model id + block + resolution + keypoints + dtype), so a
    new model or setting never reads stale features. Writes are atomic (temp file + rename)."""

    def __init__(self, root: str | Path, extractor: LocalFeatureExtractor, memory_bytes: int = 256 << 20):
        self.extractor = extractor
        self.folder = Path(root) / extractor.settings_id
        self.hits = self.misses = 0
        self.memory_bytes = memory_bytes  # decoded features kept in memory (LRU), as a shard would
        self._memory: OrderedDict[str, LocalFeatures] = OrderedDict()
        self._memory_used = 0
        # a shard's search threads and its preparation thread share one cache: the LRU moves under a lock
        self._lock = threading.Lock()

    def _remember(self, key: str, features: LocalFeatures) -> None:
        if self.memory_bytes <= 0:
            return
        with self._lock:
            if key in self._memory:
                self._memory.move_to_end(key)
                return
            self._memory[key] = features
            self._memory_used += features.nbytes
            while self._memory_used > self.memory_bytes and self._memory:
                _, old = self._memory.popitem(last=False)
                self._memory_used -= old.nbytes

    def path(self, key: str) -> Path:
        digest = hashlib.sha1(key.encode()).hexdigest()
        return self.folder / digest[:2] / f"{digest}.npz"

    def load(self, key: str) -> LocalFeatures | None:
        with self._lock:
            cached = self._memory.get(key)
            if cached is not None:
                self._memory.move_to_end(key)
                return cached
        path = self.path(key)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        features = LocalFeatures.from_bytes(data, str(path))
        self._remember(key, features)
        return features

    def store(self, key: str, features: LocalFeatures) -> int:
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = features.to_bytes()
        temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        temporary.write_bytes(data)
        os.replace(temporary, path)
        self._remember(key, features)
        return len(data)

    def get_many(self, keys: Sequence[str], paths: Sequence[str | Path]) -> list[LocalFeatures]:
        """Cached features for each (key, image path), extracting and storing the missing ones."""
        out = []
        for key, path in zip(keys, paths):
            features = self.load(key)
            if features is None:
                self.misses += 1
                features = self.extractor.extract_files([path])[0]
                self.store(key, features)
            else:
                self.hits += 1
            out.append(features)
        return out

    def disk_bytes(self) -> tuple[int, int]:
        """(files, bytes) under this settings id."""
        files = list(self.folder.rglob("*.npz")) if self.folder.is_dir() else []
        return len(files), sum(f.stat().st_size for f in files)


# ---- verification -------------------------------------------------------------------------------
def _normaliser(points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(K, n, 2) points, (K, n) mask -> (K, 3, 3) similarity T with T·p centred, mean distance √2."""
    w = mask.float()[..., None]
    count = w.sum(1).clamp(min=1)
    centre = (points * w).sum(1) / count
    spread = (((points - centre[:, None]) ** 2).sum(-1, keepdim=True).sqrt() * w).sum(1) / count
    scale = (2 ** 0.5) / spread.clamp(min=1e-6)
    T = torch.zeros(points.shape[0], 3, 3)
    T[:, 0, 0] = T[:, 1, 1] = scale[:, 0]
    T[:, 0, 2] = -scale[:, 0] * centre[:, 0]
    T[:, 1, 2] = -scale[:, 0] * centre[:, 1]
    T[:, 2, 2] = 1
    return T


def _apply(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(K, 3, 3) × (K, ..., 2) -> (K, ..., 2), with the same T for all of a candidate's points."""
    shape = points.shape
    p = points.reshape(shape[0], -1, 2)
    out = p @ T[:, :2, :2].transpose(1, 2) + T[:, None, :2, 2]
    return out.reshape(shape)


def _design(model: str, p: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear rows A, b with A·h = b for correspondences p -> q (..., s, 2); rows stacked on dim -2."""
    x, y, u, v = p[..., 0], p[..., 1], q[..., 0], q[..., 1]
    one, zero = torch.ones_like(x), torch.zeros_like(x)
    if model == "homography":   # h33 = 1, h = (h11 h12 h13 h21 h22 h23 h31 h32)
        r1 = torch.stack([x, y, one, zero, zero, zero, -x * u, -y * u], -1)
        r2 = torch.stack([zero, zero, zero, x, y, one, -x * v, -y * v], -1)
        return torch.cat([r1, r2], -2), torch.cat([u, v], -1)
    if model == "affine":       # h = (a11 a12 a13 a21 a22 a23)
        r1 = torch.stack([x, y, one, zero, zero, zero], -1)
        r2 = torch.stack([zero, zero, zero, x, y, one], -1)
        return torch.cat([r1, r2], -2), torch.cat([u, v], -1)
    # fundamental, f33 = 1: q^T F p = 0
    rows = torch.stack([u * x, u * y, u, v * x, v * y, v, x, y], -1)
    return rows, -one


def _to_matrix(model: str, h: torch.Tensor) -> torch.Tensor:
    one = torch.ones_like(h[..., :1])
    if model == "affine":
        zero = torch.zeros_like(h[..., :2])
        return torch.cat([h, zero, one], -1).reshape(*h.shape[:-1], 3, 3)
    return torch.cat([h, one], -1).reshape(*h.shape[:-1], 3, 3)


def _errors(model: str, M: torch.Tensor, p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Squared errors of correspondences p -> q (K, n, 2) under models M (K, T, 3, 3) -> (K, T, n):
    transfer error for homography / affine, Sampson distance for fundamental."""
    K, T = M.shape[:2]
    ph = torch.cat([p, torch.ones_like(p[..., :1])], -1).transpose(1, 2)           # K, 3, n
    mp = torch.bmm(M.reshape(K, T * 3, 3), ph).reshape(K, T, 3, -1)                 # one bmm per candidate
    a, b, c = mp[:, :, 0], mp[:, :, 1], mp[:, :, 2]
    u, v = q[:, None, :, 0], q[:, None, :, 1]                                       # K, 1, n
    if model == "fundamental":
        qh = torch.cat([q, torch.ones_like(q[..., :1])], -1).transpose(1, 2)
        mtq = torch.bmm(M.transpose(-1, -2)[..., :2, :].reshape(K, T * 2, 3), qh).reshape(K, T, 2, -1)
        num = (u * a + v * b + c) ** 2
        return num / (a * a + b * b + mtq[:, :, 0] ** 2 + mtq[:, :, 1] ** 2).clamp(min=1e-12)
    c = torch.where(c.abs() < 1e-8, torch.full_like(c, 1e-8), c)
    return (a / c - u) ** 2 + (b / c - v) ** 2


SAMPLE_SIZE = {"homography": 4, "affine": 3, "fundamental": 8}


def mutual_matches(query: torch.Tensor, candidates: torch.Tensor, valid: torch.Tensor,
                   min_similarity: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """query (n, C), candidates (K, m, C) unit rows, valid (K, m) -> for each query cell and candidate:
    index of its nearest candidate cell (K, n), similarity (K, n), and mutual-NN mask (K, n)."""
    # Laid out (K, n, m) so that the per-query-cell argmax reduces along contiguous memory: on 2 cores,
    # max() over the middle dimension of the (K, m, n) product took 4.4 ms and argmax over its last 5.6 ms
    # (K = 20, 576 cells each), against 2.3 ms here; a mutual match needs only the candidate cell's best
    # similarity (amax, 0.6 ms), not its argmax.
    S = torch.matmul(query, candidates.transpose(1, 2))           # K, n, m (one batched GEMM)
    if not bool(valid.all()):                                      # padding columns (unequal counts) lose
        S = S.masked_fill(~valid[:, None, :], -2.0)
    best_q, to_q = S.max(2)                                        # per query cell: best candidate cell
    best_c = S.amax(1)                                             # per candidate cell: best similarity
    mutual = best_c.gather(1, to_q) == best_q                      # ...and it is this query cell's
    if min_similarity > 0:
        mutual &= best_q > min_similarity
    return to_q, best_q, mutual


def verify(query: LocalFeatures, candidates: Sequence[LocalFeatures],
           settings: RerankSettings = MULTI_SCALE_SETTINGS, details: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Inlier counts (K,) and mutual-match counts (K,) of each candidate against the query, summed over
    the settings' scales (the features' levels, when the query and all candidates have them). A `details`
    dict receives per-candidate diagnostics of the first scale (median inlier displacement in cells)."""
    levels = settings.levels()
    inliers, matches = _verify_one_scale(query, candidates, levels[0], details)
    for i, level in enumerate(levels[1:]):
        if len(query.levels) > i and all(len(c.levels) > i for c in candidates):
            more, _ = _verify_one_scale(query.levels[i], [c.levels[i] for c in candidates], level)
            inliers = inliers + more
    return inliers, matches


def _verify_one_scale(query: LocalFeatures, candidates: Sequence[LocalFeatures], settings: RerankSettings,
                      details: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    K = len(candidates)
    if K == 0:
        return np.zeros(0), np.zeros(0)
    m = max(c.count for c in candidates)
    C = query.descriptors.shape[1]
    cand = torch.zeros(K, m, C)
    cxy = torch.zeros(K, m, 2)
    valid = torch.zeros(K, m, dtype=torch.bool)
    for k, c in enumerate(candidates):
        if c.descriptors.shape[1] != C:
            raise InputError(f"candidate local features have {c.descriptors.shape[1]} channels, the query "
                             f"{C}: extracted with other settings", field="local_features")
        cand[k, :c.count] = c.float_descriptors()
        cxy[k, :c.count] = c.points()
        valid[k, :c.count] = True
    qd, qxy = query.float_descriptors(), query.points()
    to_q, sim, mutual = mutual_matches(qd, cand, valid, settings.min_similarity)
    matches = mutual.sum(1)
    if settings.geometry == "none":
        return matches.numpy().astype(np.float64), matches.numpy()
    # Compact: keep each candidate's `max_matches` most similar mutual matches (RANSAC cost ~ matches).
    keep = max(1, min(settings.max_matches, int(matches.max())))
    top = torch.topk(sim + 4.0 * mutual.float(), keep, dim=1).indices      # mutual ones first
    mutual, sim, to_q = mutual.gather(1, top), sim.gather(1, top), to_q.gather(1, top)
    p = qxy[top]                                                   # K, M, 2 query points
    q = cxy.gather(1, to_q[..., None].expand(-1, -1, 2))           # K, M, 2 matched candidate points
    inliers, inlier_mask = ransac(p, q, mutual, sim, settings, return_mask=True)
    inliers[matches < settings.min_matches] = 0
    if details is not None:
        shift = (q - p).norm(dim=-1).masked_fill(~inlier_mask, float("nan"))
        details["displacement"] = torch.nanmedian(shift, dim=1).values.numpy()
    return inliers.numpy().astype(np.float64), matches.numpy()


def ransac(p: torch.Tensor, q: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor,
           settings: RerankSettings, return_mask: bool = False):
    """Batched RANSAC + least-squares refinement. p, q (K, n, 2), mask (K, n) -> inlier counts (K,)."""
    model, s, T = settings.geometry, SAMPLE_SIZE[settings.geometry], settings.hypotheses
    K, n = mask.shape
    # Hartley normalisation per candidate (conditioning of the linear solves)
    Tp, Tq = _normaliser(p, mask), _normaliser(q, mask)
    pn, qn = _apply(Tp, p), _apply(Tq, q)
    w = (mask.float() * weight.clamp(min=1e-3)).clone()
    w[w.sum(1) == 0] = 1.0                                          # rows without matches: any sample
    generator = torch.Generator().manual_seed(settings.seed)
    # Draws with replacement in proportion to w, by inverting the cumulative weights: the same distribution
    # as torch.multinomial(w, T * s, replacement=True), in 2.6 ms instead of 3.9 for K = 20 × 4096 draws.
    cumulative = w.cumsum(1)
    u = torch.rand(K, T * s, generator=generator) * cumulative[:, -1:]
    sample = torch.searchsorted(cumulative, u, right=True).clamp_(max=n - 1).reshape(K, T, s)
    sp = pn.gather(1, sample.reshape(K, -1, 1).expand(-1, -1, 2)).reshape(K, T, s, 2)
    sq = qn.gather(1, sample.reshape(K, -1, 1).expand(-1, -1, 2)).reshape(K, T, s, 2)
    A, b = _design(model, sp, sq)
    h, info = torch.linalg.solve_ex(A, b[..., None])
    h = h[..., 0]
    M = _to_matrix(model, h)                                       # K, T, 3, 3 in normalised coords
    M = _denormalise(model, M, Tp, Tq)
    thr2 = settings.threshold ** 2
    ok = (info == 0) & torch.isfinite(M).flatten(2).all(-1)
    if settings.preemptive and n > 2 * settings.preemptive and T > settings.preemptive:
        # Preemptive scoring (Nistér 2003): rank all samples on an evenly spaced subset of the matches
        # (they are sorted by similarity), then score only the best `preemptive` samples on all of them.
        sub = torch.linspace(0, n - 1, settings.preemptive).round().long()
        err_sub = _errors(model, M, p[:, sub], q[:, sub])
        score_sub = ((err_sub < thr2) & mask[:, None, sub] & ok[..., None]).sum(-1).float()
        score_sub = score_sub + torch.rand(score_sub.shape, generator=generator) * 0.5  # random tie-break
        top = torch.topk(score_sub, settings.preemptive, dim=1).indices
        M = M.gather(1, top[..., None, None].expand(-1, -1, 3, 3))
        ok = ok.gather(1, top)
    err = _errors(model, M, p, q)                                  # K, T', n
    inl = (err < thr2) & mask[:, None] & ok[..., None]
    counts = inl.sum(-1)                                           # K, T
    best = counts.argmax(1)
    best_inliers = inl[torch.arange(K), best]                      # K, n
    best_count = counts[torch.arange(K), best]
    Mb = M[torch.arange(K), best]
    for _ in range(settings.refine_steps):
        fitted = _least_squares(model, pn, qn, best_inliers.float(), s)
        if fitted is None:
            break
        Mr = _denormalise(model, fitted[:, None], Tp, Tq)
        err_r = _errors(model, Mr, p, q)[:, 0]
        inl_r = (err_r < thr2) & mask & torch.isfinite(err_r)
        better = inl_r.sum(1) > best_count
        best_inliers = torch.where(better[:, None], inl_r, best_inliers)
        best_count = torch.where(better, inl_r.sum(1), best_count)
        Mb = torch.where(better[:, None, None], Mr[:, 0], Mb)
    return (best_count, best_inliers) if return_mask else best_count


def _denormalise(model: str, M: torch.Tensor, Tp: torch.Tensor, Tq: torch.Tensor) -> torch.Tensor:
    """Model in normalised coordinates -> pixel (cell) coordinates, M (K, T, 3, 3)."""
    if model == "fundamental":                                     # F = Tq^T Fn Tp
        return Tq.transpose(1, 2)[:, None] @ M @ Tp[:, None]
    return torch.linalg.inv(Tq)[:, None] @ M @ Tp[:, None]         # H = Tq^-1 Hn Tp


def _least_squares(model: str, pn: torch.Tensor, qn: torch.Tensor, w: torch.Tensor, s: int) -> torch.Tensor | None:
    """Weighted linear least squares on all correspondences with weights w (K, n) -> (K, 3, 3)."""
    A, b = _design(model, pn, qn)                                  # K, r*n, d ; K, r*n
    rows = A.shape[1] // pn.shape[1]
    ww = w.repeat(1, rows)
    At = (A * ww[..., None]).transpose(1, 2)
    AtA = At @ A + 1e-6 * torch.eye(A.shape[-1])
    Atb = At @ b[..., None]
    h, info = torch.linalg.solve_ex(AtA, Atb)
    h = torch.where(((w.sum(1) >= s) & (info == 0))[:, None, None], h, torch.full_like(h, float("nan")))
    M = _to_matrix(model, h[..., 0])
    if model == "fundamental":  # enforce rank 2 (a real epipolar geometry): K small SVDs
        finite = torch.isfinite(M).flatten(1).all(1)
        if finite.any():
            U, S, Vh = torch.linalg.svd(M[finite])
            S = S.clone()
            S[:, 2] = 0
            M = M.clone()
            M[finite] = U @ torch.diag_embed(S) @ Vh
    return M


@dataclass
class RerankResult:
    order: np.ndarray      # candidate positions (into the input list), best first
    scores: np.ndarray     # fused score per input candidate
    inliers: np.ndarray    # verified inliers per input candidate
    matches: np.ndarray    # mutual nearest-neighbour matches per input candidate


def global_similarity(distances: np.ndarray) -> np.ndarray:
    """Squared L2 between unit descriptors -> cosine similarity."""
    return 1.0 - np.asarray(distances, np.float64) / 2.0


def rerank(query_features: LocalFeatures, candidate_features: Sequence[LocalFeatures],
           global_distances: Sequence[float], settings: RerankSettings = MULTI_SCALE_SETTINGS) -> RerankResult:
    """Re-order candidates (in global order) by inliers + fusion_weight × global similarity.
    Ties keep the global order (stable sort)."""
    distances = np.asarray(global_distances, np.float64)
    if len(distances) != len(candidate_features):
        raise InputError(f"{len(candidate_features)} candidates but {len(distances)} distances",
                         field="global_distances")
    inliers, matches = verify(query_features, candidate_features, settings)
    scores = inliers + settings.fusion_weight * global_similarity(distances)
    order = np.argsort(-scores, kind="stable")
    return RerankResult(order=order, scores=scores, inliers=inliers, matches=matches)


# ---- re-ranking a gallery store's predictions ----------------------------------------------------
RERANK_CONFIDENCE_TEMPERATURE = 4.0  # in score units (≈ inliers): 4 more inliers make a candidate e× as likely


class GalleryReranker:
    """A store's gallery local features and the settings that verify them (vpr.search.rerank_hits uses
    it, in the shard and in LocalSearcher). Gallery local features are cached beside each city's
    versions, <store>/<city>/local-features/<settings id>/, keyed by item key, so every version of the
    city (and every rebuild) shares them and only new items are extracted.

    In a cluster this belongs in the shard that holds the city (services/shard/servicer.py, Search):
    measured on Gardens Point at the served settings (MULTI_SCALE_SETTINGS), a gallery image's local
    features take about 65 KB on disk (int8, compressed; 576 cells at 512 px and 220 at 320 px, 112
    channels; 47 KB with SINGLE_SCALE_SETTINGS), the query's about as much. Verifying in the shard sends
    the query's features once per shard; verifying in the router would pull rerank_k × 65 KB (~1.3 MB
    per query at K = 20) from the shards: 20×
    the traffic, and the shard already holds the items in memory. So the shard re-ranks its own top K and
    the router merges by the fused score."""

    def __init__(self, store_root: str | Path, model, settings: RerankSettings | None = None):
        self.root = Path(store_root)
        self.extractor = LocalFeatureExtractor(model, settings)  # None: settings_for the model's scales
        self.settings = self.extractor.settings
        self._caches: dict[str, LocalFeatureCache] = {}

    def cache(self, city: str) -> LocalFeatureCache:
        if city not in self._caches:
            self._caches[city] = LocalFeatureCache(self.root / city / "local-features", self.extractor)
        return self._caches[city]

    def prepare(self, gallery, progress=None) -> dict:
        """Extract and cache the local features of every item of a GalleryVersion that lacks them."""
        cache = self.cache(gallery.city)
        extracted = 0
        for item in gallery.items:
            if not cache.path(item["key"]).exists():
                cache.store(item["key"], self.extractor.extract_files([item["path"]])[0])
                extracted += 1
            if progress:
                progress(1)
        files, size = cache.disk_bytes()
        return {"city": gallery.city, "settings_id": self.extractor.settings_id, "extracted": extracted,
                "files": files, "bytes": size, "bytes_per_image": size / max(files, 1)}

    def query_features(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, list[LocalFeatures]]:
        """Global descriptors and local features of query images (one pass when they share it)."""
        return self.extractor.embed_with_local_features(images)
