"""Day -> night domain adaptation for training: FDA style transfer and a gradient-reversal domain head.

FDA (Yang & Soatto, "Fourier Domain Adaptation", CVPR 2020): an image keeps its spectrum's phase (its
content) and takes the low-frequency amplitude (its global style: light, colour cast) of another image,
inside a centred square of half-width L·min(H, W). Used as an augmentation: a day query restyled by a night
image is trained on beside the untouched one.

Gradient reversal (Ganin & Lempitsky, 2015): a day/night classifier on the descriptors, behind a layer that
is the identity forwards and negates (and scales) the gradient backwards, so the descriptor learns to make
day and night indistinguishable while the classifier tries to tell them apart.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from vpr.errors import InputError


def fda(source: np.ndarray, target: np.ndarray, band: float) -> np.ndarray:
    """`source` (H×W×3 uint8) with the low-frequency amplitude of `target` (resized to it), `band` = L in
    [0, 0.5]: the half-width of the swapped square as a share of the shorter side. L = 0 returns `source`."""
    if not 0.0 <= band <= 0.5:
        raise InputError(f"the FDA band L must be in [0, 0.5], got {band}", field="band")
    if source.ndim != 3 or source.shape[2] != 3 or source.dtype != np.uint8:
        raise InputError(f"FDA needs an H×W×3 uint8 image, got {source.dtype} {source.shape}", field="source")
    height, width = source.shape[:2]
    half = int(np.floor(band * min(height, width)))
    if half == 0:
        return source.copy()
    if target.shape[:2] != (height, width):
        from PIL import Image  # noqa: PLC0415 - only a mismatched target needs resizing

        target = np.asarray(Image.fromarray(target).resize((width, height), Image.Resampling.BILINEAR))
    src = np.fft.fftshift(np.fft.fft2(source.astype(np.float64), axes=(0, 1)), axes=(0, 1))
    tgt = np.fft.fftshift(np.fft.fft2(target.astype(np.float64), axes=(0, 1)), axes=(0, 1))
    amplitude, phase = np.abs(src), np.angle(src)
    cy, cx = height // 2, width // 2
    window = (slice(cy - half, cy + half + 1), slice(cx - half, cx + half + 1))
    amplitude[window] = np.abs(tgt)[window]
    mixed = np.fft.ifft2(np.fft.ifftshift(amplitude * np.exp(1j * phase), axes=(0, 1)), axes=(0, 1)).real
    return np.clip(np.round(mixed), 0, 255).astype(np.uint8)


class _ReverseGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight):
        ctx.weight = weight
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        return -ctx.weight * grad, None


class GradientReversal(nn.Module):
    """Identity forwards; backwards, the gradient times −`weight`."""

    def __init__(self, weight: float = 1.0):
        super().__init__()
        self.weight = weight

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _ReverseGradient.apply(x, self.weight)


class DomainHead(nn.Module):
    """Day (0) / night (1) logits from descriptors, behind gradient reversal."""

    def __init__(self, dim: int):
        super().__init__()
        self.reverse = GradientReversal(1.0)
        self.classify = nn.Linear(dim, 1)

    def forward(self, descriptors: torch.Tensor) -> torch.Tensor:
        return self.classify(self.reverse(descriptors)).squeeze(-1)
