"""The product's global descriptor: the model's descriptors at several input scales, averaged
(multi-scale; default 320+512 px long sides), on either forward engine (vpr.forward). Plus a query-only
image normalisation (e.g. CLAHE at night), one of the bench's levers.

    embedder = MultiScaleEmbedder(model)                       # 320+512, eager torch
    embedder = MultiScaleEmbedder(model, (320, 512), OnnxForward.from_model(model, cache, threads=2))

Both embedders look like an ImageEmbedder to the gallery store and the searchers (model_id,
descriptor_dim, embed_pixels, embed_files). Multi-scale changes the descriptors, so the model_id says so
("-ms320+512") and a gallery built with it never mixes with single-scale descriptors. VPR's embedder and
the embedder service compute the same thing (services/embedder/servicer.py runs each scale through its
micro-batcher and sums as here).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import numpy as np
import torch

from vpr.errors import InputError
from vpr.forward import TorchForward
from vpr.images import decode_image, resize_long_side

# The scales chosen on Gardens Point day_left → night_right only (global R@20 0.990 vs 0.985 at 320 alone,
# R@1 0.565 vs 0.505; 320+448: 0.975, 320+640: 0.985), frozen for every other benchmark. The re-ranker's
# local features (vpr.rerank.MULTI_SCALE_SETTINGS, 512 and 320 px) come from these two passes.
DEFAULT_LONG_SIDES = (320, 512)
BATCH = 8  # images per forward pass when embedding many (galleries)


def parse_long_sides(value) -> tuple[int, ...]:
    """"320,512" or a sequence of ints -> (320, 512); "" or None -> () (the model's own input size only)."""
    if value is None or value == "" or value == ():
        return ()
    parts = value.split(",") if isinstance(value, str) else list(value)
    try:
        sides = tuple(int(str(part).strip()) for part in parts)
    except ValueError:
        raise InputError(f"long sides must be comma-separated pixel counts such as 320,512, got {value!r}",
                         field="long_sides") from None
    if any(not 32 <= side <= 4096 for side in sides) or len(set(sides)) != len(sides):
        raise InputError(f"long sides must be distinct, each 32 to 4096 pixels, got {value!r}", field="long_sides")
    return sides


def combine_scales(per_scale: np.ndarray) -> np.ndarray:
    """(N, S, D) descriptors of N images at S scales -> (N, D): their L2-normalised sum (= mean). The one
    definition of the multi-scale descriptor: the embedders' batched path and the library both call it."""
    total = np.asarray(per_scale, np.float32).sum(1)
    return (total / np.maximum(np.linalg.norm(total, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def descriptor_model_id(model, long_sides: Sequence[int]) -> str:
    """The id of `model`'s descriptors averaged over `long_sides`: the model's id, plus "-ms320+512" unless
    the scales are just its own input size (one scale at input_long_side is the model's own descriptor,
    whatever the engine). Galleries, shards and embedders compare these ids, so scales never mix."""
    sides = tuple(long_sides) or (model.input_long_side,)
    if sides == (model.input_long_side,):
        return model.model_id
    return f"{model.model_id}-ms{'+'.join(map(str, sides))}"


class MultiScaleModel:
    """A VPRModel seen as a multi-scale one: the same weights, plus the long sides whose descriptors are
    averaged (`long_sides`) and the engine that runs each pass (`forward`: vpr.forward.TorchForward by
    default, or OnnxForward). Everything else (backbone, preprocess, input_long_side, model_id) is the
    wrapped model's, so local features extracted through it are the single-scale model's and share its
    caches. vpr.rerank.LocalFeatureExtractor reads `long_sides` to compute the query's multi-scale global
    descriptor and its local features in the same passes."""

    def __init__(self, model, long_sides: Sequence[int], forward=None):
        self.base = model
        self.long_sides = tuple(long_sides)
        self.forward = forward or TorchForward(model)

    def __getattr__(self, name):
        return getattr(self.base, name)

    def __call__(self, *args, **kwargs):
        return self.base(*args, **kwargs)

    def eval(self) -> MultiScaleModel:
        self.base.eval()
        return self

    def embed_image(self, image: np.ndarray, block: int | None = None, capture: Sequence[int] = ()):
        """One image -> (L2-normalised mean descriptor (D,), {long side: block output (C, h, w)} for the
        sides in `capture`, taken from those sides' passes)."""
        per_scale, maps = [], {}
        for side in self.long_sides:
            wanted = block if block is not None and side in capture else None
            descriptor, fmap = self.forward(resize_long_side(image, side)[None], wanted)
            per_scale.append(descriptor[0])
            if wanted is not None:
                maps[side] = fmap[0]
        return torch.from_numpy(combine_scales(np.stack(per_scale)[None])[0]), maps

    @property
    def descriptor_model_id(self) -> str:
        """The id of this model's multi-scale descriptors (model_id stays the wrapped model's: local
        features do not depend on the scales averaged)."""
        return descriptor_model_id(self.base, self.long_sides)


class MultiScaleEmbedder:
    """Global descriptor = L2-normalised mean of the model's descriptors at several long sides.

    `model` is a MultiScaleModel view of the given VPRModel, so a re-ranker built on this embedder's
    model (vpr.api.VPR.reranker) embeds queries at the same scales, capturing local features from the
    pass at its own long side when that is one of them (no extra pass)."""

    def __init__(self, model, long_sides: Sequence[int] = DEFAULT_LONG_SIDES, forward=None):
        base = model.base if isinstance(model, MultiScaleModel) else model
        self.model = MultiScaleModel(base.eval(), long_sides, forward)
        self.long_sides = self.model.long_sides
        self.images_embedded = 0

    @property
    def model_id(self) -> str:
        return self.model.descriptor_model_id

    @property
    def descriptor_dim(self) -> int:
        return self.model.descriptor_dim

    def embed_pixels(self, images: Sequence[np.ndarray], progress: Callable[[int], None] | None = None) -> np.ndarray:
        """Descriptors (N, D) for H×W×3 uint8 images of any sizes, in input order: images of one shape go
        through each scale's pass together, BATCH at a time (nothing squashed or padded)."""
        out = np.zeros((len(images), self.descriptor_dim), np.float32)
        by_shape: dict[tuple, list[int]] = {}
        for index, image in enumerate(images):
            by_shape.setdefault(image.shape, []).append(index)
        for indices in by_shape.values():
            for start in range(0, len(indices), BATCH):
                chunk = indices[start:start + BATCH]
                out[chunk] = combine_scales(np.stack([
                    self.model.forward(np.stack([resize_long_side(images[i], side) for i in chunk]))[0]
                    for side in self.long_sides], axis=1))
                self.images_embedded += len(chunk)
                if progress:
                    progress(len(chunk))
        return out

    def embed_files(self, paths: Iterable[str], progress: Callable[[int], None] | None = None) -> np.ndarray:
        """Decode (with the product's safety limits) and embed, a window of files at a time (bounded memory)."""
        paths = list(paths)
        parts = [self.embed_pixels([decode_image(p).pixels for p in paths[start:start + 8 * BATCH]], progress)
                 for start in range(0, len(paths), 8 * BATCH)]
        return np.concatenate(parts) if parts else np.zeros((0, self.descriptor_dim), np.float32)


class QueryNormalizingEmbedder:
    """Wraps an embedder; every image it embeds goes through `normalize` first. Use it for queries only
    (the gallery keeps the wrapped embedder's descriptors: same model_id)."""

    def __init__(self, embedder, normalize: Callable[[np.ndarray], np.ndarray]):
        self.embedder, self.normalize = embedder, normalize

    def __getattr__(self, name):
        return getattr(self.embedder, name)

    def embed_pixels(self, images, progress=None):
        return self.embedder.embed_pixels([self.normalize(image) for image in images], progress)

    def embed_files(self, paths, progress=None):
        paths = list(paths)
        if not paths:
            return np.zeros((0, self.embedder.descriptor_dim), np.float32)
        return np.concatenate([self.embed_pixels([decode_image(p).pixels], progress) for p in paths])
