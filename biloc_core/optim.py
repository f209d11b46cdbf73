"""Optimizer and learning-rate schedule: AdamW with per-group weight decay, linear warm-up then cosine per iteration.

DiffLoc/BiLoc: AdamW (weight decay 0.01), warm-up (5 epochs) then cosine annealing stepped every iteration.
BNN recipes (ReActNet, BHViT) train the latent weights of binary layers without weight decay, since decay pulls
them towards the sign flip at 0; :func:`build_adamw` puts those, biases, norms and learnable scales in a
no-decay group.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import nn

from biloc_core.errors import ConfigError


def build_adamw(
    modules: Iterable[nn.Module],
    lr: float,
    weight_decay: float,
    binary_weight_decay: float = 0.0,
    betas: tuple[float, float] = (0.9, 0.999),
) -> torch.optim.AdamW:
    """AdamW over the trainable parameters of ``modules`` in three groups (names kept in ``group["name"]``):

    "decay": real-valued weight matrices/kernels (ndim >= 2) with ``weight_decay``; "binary": weights of binary
    multiply-accumulate sites (modules with ``binary = True``) with ``binary_weight_decay``; "no_decay": biases,
    norms, scales (ndim < 2).
    """
    decay, binary, no_decay = [], [], []
    seen: set[int] = set()
    for module in modules:
        for sub in module.modules():
            is_binary = bool(getattr(sub, "binary", False))
            for p in sub.parameters(recurse=False):
                if not p.requires_grad or id(p) in seen:
                    continue
                seen.add(id(p))
                if p.ndim < 2:
                    no_decay.append(p)
                elif is_binary:
                    binary.append(p)
                else:
                    decay.append(p)
    groups = [
        {"params": decay, "weight_decay": weight_decay, "name": "decay"},
        {"params": binary, "weight_decay": binary_weight_decay, "name": "binary"},
        {"params": no_decay, "weight_decay": 0.0, "name": "no_decay"},
    ]
    groups = [g for g in groups if g["params"]]
    if not groups:
        raise ConfigError("no trainable parameters to optimise")
    return torch.optim.AdamW(groups, lr=lr, betas=betas)


class WarmupCosine:
    """lr(step) = base * (step + 1) / warmup for step < warmup, then
    base * (min_ratio + (1 - min_ratio) * 0.5 (1 + cos(pi * (step - warmup) / (total - warmup)))).

    Stepped once per optimizer step; ``state_dict``/``load_state_dict`` hold only the step counter (JSON).
    """

    def __init__(
        self, optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: int, min_ratio: float = 0.0
    ) -> None:
        if total_steps < 1 or warmup_steps < 0:
            raise ConfigError(f"need total_steps >= 1 and warmup_steps >= 0; found {total_steps}, {warmup_steps}")
        self.optimizer = optimizer
        self.total_steps = int(total_steps)
        self.warmup_steps = min(int(warmup_steps), self.total_steps)
        self.min_ratio = float(min_ratio)
        self.base_lrs = [g.get("initial_lr", g["lr"]) for g in optimizer.param_groups]
        for g, base in zip(optimizer.param_groups, self.base_lrs, strict=True):
            g["initial_lr"] = base
        self.step_count = 0
        self._apply()

    def factor(self, step: int) -> float:
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        span = max(self.total_steps - self.warmup_steps, 1)
        progress = min(max(step - self.warmup_steps, 0) / span, 1.0)
        return self.min_ratio + (1.0 - self.min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def _apply(self) -> None:
        f = self.factor(self.step_count)
        for g, base in zip(self.optimizer.param_groups, self.base_lrs, strict=True):
            g["lr"] = base * f

    def step(self) -> None:
        self.step_count += 1
        self._apply()

    def state_dict(self) -> dict:
        return {"step_count": self.step_count, "total_steps": self.total_steps, "warmup_steps": self.warmup_steps}

    def load_state_dict(self, state: dict) -> None:
        self.step_count = int(state["step_count"])
        self._apply()
