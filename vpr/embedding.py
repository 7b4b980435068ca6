"""Images → descriptors with a loaded model: the one place the product runs a forward pass.

The input-size policy lives here (long side resized to the model's `input_long_side`,
aspect kept), and batches only ever group images of one shape, so nothing is squashed
or padded.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence

import numpy as np
import torch

from vpr.images import decode_image, resize_long_side

Progress = Callable[[int], None]


class ImageEmbedder:
    """Wraps a VPRModel; counts every image it embeds, so tests can see what was (re)computed."""

    def __init__(self, model, batch_size: int = 16):
        self.model = model.eval()
        self.batch_size = batch_size
        self.images_embedded = 0

    @property
    def model_id(self) -> str:
        return self.model.model_id

    @property
    def descriptor_dim(self) -> int:
        return self.model.descriptor_dim

    def prepare(self, pixels: np.ndarray) -> np.ndarray:
        """H×W×3 uint8 at the model's input size (the product's single resize policy)."""
        return resize_long_side(pixels, self.model.input_long_side)

    def embed_pixels(self, images: Sequence[np.ndarray], progress: Progress | None = None) -> np.ndarray:
        """Descriptors (N, D) float32 for H×W×3 uint8 images of any sizes, in input order."""
        prepared = [self.prepare(image) for image in images]
        return self.embed_prepared(prepared, progress)

    def embed_prepared(self, prepared: Sequence[np.ndarray], progress: Progress | None = None) -> np.ndarray:
        output = np.zeros((len(prepared), self.descriptor_dim), dtype=np.float32)
        by_shape: dict[tuple, list[int]] = defaultdict(list)
        for index, image in enumerate(prepared):
            by_shape[image.shape].append(index)
        for indices in by_shape.values():
            for start in range(0, len(indices), self.batch_size):
                chunk = indices[start:start + self.batch_size]
                output[chunk] = self._forward(np.stack([prepared[i] for i in chunk]))
                if progress:
                    progress(len(chunk))
        return output

    def embed_files(self, paths: Iterable[str], progress: Progress | None = None) -> np.ndarray:
        """Decode (with the product's safety limits) and embed, a batch of files at a time."""
        paths = list(paths)
        parts = []
        window = self.batch_size * 8  # bound memory: only this many decoded images at once
        for start in range(0, len(paths), window):
            pixels = [self.prepare(decode_image(p).pixels) for p in paths[start:start + window]]
            parts.append(self.embed_prepared(pixels, progress))
        return np.concatenate(parts) if parts else np.zeros((0, self.descriptor_dim), np.float32)

    @torch.inference_mode()
    def _forward(self, batch: np.ndarray) -> np.ndarray:
        tensor = torch.from_numpy(batch).permute(0, 3, 1, 2).contiguous()
        descriptors = self.model(self.model.preprocess(tensor))
        self.images_embedded += len(batch)
        return descriptors.float().numpy()
