"""Images → global descriptors: the one class that embeds an image, here, in the CLI and in the services.

    embedder = Embedder(model)                                   # its own input size, eager torch
    embedder = Embedder(model, (320, 512), OnnxForward.from_model(model, cache, threads=2))
    descriptors = embedder.embed_pixels(images)                  # (N, D) float32, in input order

The descriptor is the L2-normalised mean of the model's descriptors at `long_sides` (vpr.multiscale;
one side, the model's own input size, is its plain descriptor). Each image is resized so its long side
is the pass's (aspect kept), and a batch only ever groups images of one shape, so nothing is squashed
or padded. The model id says which scales were averaged, so a gallery never mixes them. The forward
engine (vpr.forward) runs each pass; re-ranking's local features come out of the same passes
(vpr.rerank.LocalFeatureExtractor uses `embed_image`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import numpy as np
import torch

from vpr.forward import TorchForward
from vpr.images import decode_image, resize_long_side
from vpr.multiscale import combine_scales, descriptor_model_id

Progress = Callable[[int], None]
BATCH = 8  # images per forward pass when embedding many (galleries)


class Embedder:
    """A VPRModel at one or more scales, each pass run by `forward`; counts every image it embeds, so
    tests can see what was (re)computed."""

    def __init__(self, model, long_sides: Sequence[int] = (), forward=None):
        self.model = model.eval()
        self.long_sides = tuple(long_sides) or (model.input_long_side,)
        self.forward = forward or TorchForward(model)
        self.images_embedded = 0

    @property
    def model_id(self) -> str:
        """The descriptors' id: the model's, plus "-ms320+512" when several scales are averaged."""
        return descriptor_model_id(self.model, self.long_sides)

    @property
    def descriptor_dim(self) -> int:
        return self.model.descriptor_dim

    def embed_pixels(self, images: Sequence[np.ndarray], progress: Progress | None = None) -> np.ndarray:
        """Descriptors (N, D) for H×W×3 uint8 images of any sizes, in input order: images of one shape go
        through each scale's pass together, BATCH at a time."""
        out = np.zeros((len(images), self.descriptor_dim), np.float32)
        by_shape: dict[tuple, list[int]] = {}
        for index, image in enumerate(images):
            by_shape.setdefault(image.shape, []).append(index)
        for indices in by_shape.values():
            for start in range(0, len(indices), BATCH):
                chunk = indices[start : start + BATCH]
                out[chunk] = combine_scales(
                    np.stack(
                        [
                            self.forward(np.stack([resize_long_side(images[i], side) for i in chunk]))[0]
                            for side in self.long_sides
                        ],
                        axis=1,
                    )
                )
                self.images_embedded += len(chunk)
                if progress:
                    progress(len(chunk))
        return out

    def embed_files(self, paths: Iterable[str], progress: Progress | None = None) -> np.ndarray:
        """Decode (with the product's safety limits) and embed, a window of files at a time (bounded memory)."""
        paths = list(paths)
        parts = [
            self.embed_pixels([decode_image(p).pixels for p in paths[start : start + 8 * BATCH]], progress)
            for start in range(0, len(paths), 8 * BATCH)
        ]
        return np.concatenate(parts) if parts else np.zeros((0, self.descriptor_dim), np.float32)

    def embed_image(
        self, image: np.ndarray, block: int | None = None, capture: Sequence[int] = ()
    ) -> tuple[torch.Tensor, dict[int, torch.Tensor]]:
        """One image -> (its descriptor (D,), {long side: block output (C, h, w)} for the sides in
        `capture`, taken from those sides' own passes)."""
        per_scale, maps = [], {}
        for side in self.long_sides:
            wanted = block if block is not None and side in capture else None
            descriptor, fmap = self.forward(resize_long_side(image, side)[None], wanted)
            per_scale.append(descriptor[0])
            if wanted is not None:
                maps[side] = fmap[0]
        return torch.from_numpy(combine_scales(np.stack(per_scale)[None])[0]), maps
