"""Inverted dropout with a cheap 16-bit mask, for the stage-2 layers (`attention`)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["Dropout"]


class Dropout(nn.Module):
    """Inverted dropout (each element zeroed with probability p, the rest scaled by 1/(1 - p)),
    with a cheap mask: 16 random bits per element, drawn four elements to one 64-bit integer,
    so p is rounded to a multiple of 1/65536 (0.1 becomes 6554/65536 = 0.100006). On a CPU
    that is about 3x faster than `nn.Dropout`'s Bernoulli draws, which over the 262,144 voxels
    of the self-attention layers cost as much as the attention itself. The mask kept for the
    backward pass is bool (one byte per element). The draws come from torch's generator, so
    seeding and a checkpoint's random state repeat them exactly.
    """

    def __init__(self, p: float = 0.1):
        super().__init__()
        if not 0 <= p < 1:
            raise ValueError(f"Dropout: p must lie in [0, 1), got {p}")
        self.p = p
        self.threshold = -(2**15) + round(p * 2**16)  # int16 draws below it are dropped

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.threshold == -(2**15):
            return x
        n = x.numel()
        bits = torch.empty((n + 3) // 4, dtype=torch.int64, device=x.device).random_(-(2**63), 2**63 - 1)
        keep = bits.view(torch.int16)[:n].view(x.shape) >= self.threshold  # (*x.shape) bool
        return torch.where(keep, x, 0.0).mul_(1 / (1 - self.p))

    def extra_repr(self) -> str:
        return f"p={self.p}"
