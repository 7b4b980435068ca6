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

from vpr.images import decode_image, resize_long_side


class MultiScaleEmbedder:
    """Global descriptor = L2-normalised mean of the model's descriptors at several long sides."""

    def __init__(self, model, long_sides: Sequence[int] = (320, 640)):
        self.model = model.eval()
        self.long_sides = tuple(long_sides)
        self.images_embedded = 0

    @property
    def model_id(self) -> str:
        return f"{self.model.model_id}-ms{'+'.join(map(str, self.long_sides))}"

    @property
    def descriptor_dim(self) -> int:
        return self.model.descriptor_dim

    @torch.inference_mode()
    def embed_pixels(self, images: Sequence[np.ndarray], progress: Callable[[int], None] | None = None) -> np.ndarray:
        out = np.zeros((len(images), self.descriptor_dim), np.float32)
        for i, image in enumerate(images):
            total = 0
            for side in self.long_sides:
                x = torch.from_numpy(np.ascontiguousarray(resize_long_side(image, side)))[None].permute(0, 3, 1, 2)
                total = total + self.model(self.model.preprocess(x.contiguous()))[0]
            out[i] = torch.nn.functional.normalize(total, dim=0).numpy()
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
