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
import torch.nn.functional as F
from torch import nn

from vpr.datasets import ImageRecord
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


def is_night(record: ImageRecord) -> bool:
    """A training image marked night by its manifest's `night` column (no column: day)."""
    return str(record.extra.get("night", "")).lower() in ("1", "true")


class DayNight:
    """The adaptation an objective adds, from its settings: with `fda_band`, each of the `day` images (of
    `paths`) restyled by a random night one, cached in the trunk under a key of its own (`styled`, by
    position); with `revgrad_weight`, the day/night head behind gradient reversal (`domain_loss`)."""

    def __init__(self, settings, trainable, paths: list[str], night: np.ndarray, day, rng: np.random.Generator):
        self.weight = settings.revgrad_weight
        self.styled: dict[int, str] = {}
        self.domain = None
        if not (settings.fda_band or settings.revgrad_weight):
            return
        if not (night.any() and (~night).any()):
            raise InputError("FDA and gradient reversal need day and night training images (a `night` column)")
        if settings.fda_band:
            nights, day = np.flatnonzero(night), [int(i) for i in day]
            trainable.trunk.add(
                self._styles(trainable.trunk, paths, day, nights, settings.fda_band, rng), len(day), "FDA night styles"
            )
        if settings.revgrad_weight:
            self.domain = DomainHead(trainable.model.descriptor_dim).to(trainable.device)

    def _styles(self, trunk, paths, day, nights, band, rng):
        for i in day:
            target = trunk.pixels(paths[int(rng.choice(nights))])
            self.styled[i] = f"{paths[i]}#fda"
            yield self.styled[i], fda(trunk.pixels(paths[i]), target, band)

    def parameters(self) -> list:
        return [] if self.domain is None else list(self.domain.parameters())

    def domain_loss(self, descriptors: torch.Tensor, night: list[float]) -> torch.Tensor:
        """λd × the head's cross-entropy over `descriptors` (N, D) of images whose domains are `night`
        (1 night or night-styled, 0 day); zero without the head."""
        if self.domain is None:
            return torch.zeros((), device=descriptors.device)
        labels = torch.tensor(night, device=descriptors.device)
        return self.weight * F.binary_cross_entropy_with_logits(self.domain(descriptors), labels)

    def state(self) -> dict | None:
        return None if self.domain is None else self.domain.state_dict()

    def load(self, state: dict | None) -> None:
        if self.domain is not None and state:
            self.domain.load_state_dict(state)
