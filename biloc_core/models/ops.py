"""Small real-valued operator modules, so that cost counting (``biloc_core.complexity``) sees every product."""

from __future__ import annotations

import torch
from torch import nn


class Matmul(nn.Module):
    """Real-valued batched matrix product a @ b: (..., n, k) x (..., k, m) -> (..., n, m).

    A module (not a bare ``@``) so that forward hooks count its n * k * m multiply-accumulates per batch entry,
    as attention's Q K^T and A V products are counted by the Bi-Real Net / ReActNet protocol.
    """

    binary = False

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.matmul(a, b)


class DropPath(nn.Module):
    """Stochastic depth: zero a whole sample's residual branch with probability p in training (scaled by 1/(1-p))."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep
