"""Where a training run computes: the device, chosen automatically, and its precision.

A GPU, when torch sees one, trains in mixed precision (float16 autocast, with a gradient scaler so small
gradients do not underflow); the CPU trains in float32, where float16 kernels are slower, not faster.
"""

from __future__ import annotations

import torch

from vpr.errors import InputError

DEVICES = ("auto", "cpu", "cuda")


def training_device(name: str = "auto") -> torch.device:
    """ "auto": the GPU when one is present, else the CPU."""
    if name not in DEVICES:
        raise InputError(f"device must be one of {DEVICES}, got {name!r}", field="device")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    elif name == "cuda" and not torch.cuda.is_available():
        raise InputError("device cuda was asked for, but torch sees no GPU here", field="device")
    return torch.device(name)


class Precision:
    """Mixed precision on a GPU, full precision elsewhere: the forward pass under `autocast()`, the
    backward pass and step through `step()`."""

    def __init__(self, device: torch.device):
        self.device = device
        self.mixed = device.type == "cuda"
        self.scaler = torch.amp.GradScaler(device.type, enabled=self.mixed)

    def autocast(self):
        return torch.autocast(device_type=self.device.type, dtype=torch.float16, enabled=self.mixed)

    def step(self, loss: torch.Tensor, optimizer: torch.optim.Optimizer) -> None:
        self.scaler.scale(loss).backward()
        self.scaler.step(optimizer)
        self.scaler.update()
