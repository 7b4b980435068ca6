"""Embedders for measuring global-descriptor levers without changing the model: several input scales
averaged (multi-scale descriptors), and a query-only image normalisation (e.g. CLAHE at night).

Both look like an ImageEmbedder to the gallery store and the searchers (model_id, descriptor_dim,
embed_pixels, embed_files). The multi-scale one changes the descriptors, so its model_id says so and a
gallery built with it never mixes with single-scale descriptors.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import numpy as np
import torch

from vpr.forward import TorchForward
from vpr.images import decode_image, resize_long_side


# The scales chosen on Gardens Point day_left → night_right only (global R@20 0.990 vs 0.985 at 320 alone,
# R@1 0.565 vs 0.505; 320+448: 0.975, 320+640: 0.985), frozen for every other benchmark. The re-ranker's
# default local features (vpr.rerank.DEFAULT_SETTINGS, 512 px) come from the 512 pass.
DEFAULT_LONG_SIDES = (320, 512)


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

    def eval(self) -> "MultiScaleModel":
        self.base.eval()
        return self

    def embed_image(self, image: np.ndarray, block: int | None = None, capture: Sequence[int] = ()):
        """One image -> (L2-normalised mean descriptor (D,), {long side: block output (C, h, w)} for the
        sides in `capture`, taken from those sides' passes)."""
        total, maps = 0, {}
        for side in self.long_sides:
            wanted = block if block is not None and side in capture else None
            descriptor, fmap = self.forward(resize_long_side(image, side)[None], wanted)
            total = total + descriptor[0]
            if wanted is not None:
                maps[side] = fmap[0]
        return torch.nn.functional.normalize(torch.from_numpy(np.asarray(total, np.float32)), dim=0), maps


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
        """The model's id, plus "-ms320+512" when the scales are not just the model's own input size (one
        scale at input_long_side gives the model's own descriptors, whatever the engine)."""
        if self.long_sides == (self.model.input_long_side,):
            return self.model.model_id
        return f"{self.model.model_id}-ms{'+'.join(map(str, self.long_sides))}"

    @property
    def descriptor_dim(self) -> int:
        return self.model.descriptor_dim

    def embed_pixels(self, images: Sequence[np.ndarray], progress: Callable[[int], None] | None = None) -> np.ndarray:
        out = np.zeros((len(images), self.descriptor_dim), np.float32)
        for i, image in enumerate(images):
            out[i] = self.model.embed_image(image)[0].numpy()
            self.images_embedded += 1
            if progress:
                progress(1)
        return out

    def embed_files(self, paths: Iterable[str], progress: Callable[[int], None] | None = None) -> np.ndarray:
        paths = list(paths)
        parts = [self.embed_pixels([decode_image(p).pixels], progress) for p in paths]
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
