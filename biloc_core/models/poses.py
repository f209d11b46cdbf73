"""Pose parameterisation of the diffusion decoder: x = [t_norm (3), log q (3)] per frame.

t_norm = (t - mean_t) / std_t with the training poses' statistics (float64: UTM coordinates are ~5.7e6 m);
log q = arccos(q_w) q_v / |q_v| with q_w >= 0 (DiffLoc; rotation not normalised). Quaternions are scalar-first
(w, x, y, z). NumPy functions reuse ``biloc_core.geometry``; torch equivalents are given for in-graph use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from biloc_core import geometry
from biloc_core.errors import ConfigError, PoseError


@dataclass(frozen=True)
class PoseStats:
    """Translation statistics of the training poses (metres, float64), as mean / std per axis."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def __post_init__(self) -> None:
        mean = tuple(float(v) for v in self.mean)
        std = tuple(float(v) for v in self.std)
        if len(mean) != 3 or len(std) != 3:
            raise ConfigError(f"pose statistics need 3 means and 3 stds, got {mean}, {std}")
        if not all(np.isfinite(mean)) or not all(np.isfinite(s) and s > 0 for s in std):
            raise ConfigError(f"pose statistics must be finite with std > 0, got mean {mean}, std {std}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    @classmethod
    def from_translations(cls, t: np.ndarray, min_std: float = 1.0) -> PoseStats:
        """Statistics of translations (N, 3) metres; stds below ``min_std`` m are raised to it.

        The floor keeps an axis that barely moves (z on flat ground: std 0) in metres. With a tiny floor, a
        centimetre of z (an augmented copy lowered by up to 1 m, a kerb in a real drive) would become a target of
        hundreds of standard deviations, and the decoder's x0 clip would pin z to millimetres of the mean.
        """
        t = geometry.as_f64(t).reshape(-1, 3)
        if t.shape[0] == 0:
            raise PoseError("cannot compute pose statistics of zero poses")
        return cls(tuple(t.mean(axis=0)), tuple(np.maximum(t.std(axis=0), min_std)))

    def to_dict(self) -> dict:
        return {"mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_dict(cls, d: dict) -> PoseStats:
        return cls(tuple(d["mean"]), tuple(d["std"]))

    def encode(self, t: np.ndarray, q: np.ndarray) -> np.ndarray:
        """t (..., 3) metres, q (..., 4) -> x (..., 6) float64 = [t_norm, log q]."""
        t = geometry.as_f64(t)
        tn = (t - np.asarray(self.mean)) / np.asarray(self.std)
        return np.concatenate([tn, geometry.quat_log(q)], axis=-1)

    def decode(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x (..., 6) -> (t (..., 3) metres float64, q (..., 4) unit, w >= 0)."""
        x = geometry.as_f64(x)
        if x.shape[-1] != 6:
            raise PoseError(f"expected poses (..., 6), got shape {x.shape}")
        t = x[..., :3] * np.asarray(self.std) + np.asarray(self.mean)
        return t, geometry.canonical_quat(geometry.quat_exp(x[..., 3:]))


def quat_log_torch(q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Torch version of :func:`biloc_core.geometry.quat_log`: (..., 4) -> (..., 3)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(eps)
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    n = v.norm(dim=-1, keepdim=True)
    ang = torch.arccos(q[..., :1].clamp(-1.0, 1.0))
    return torch.where(n > eps, ang * v / n.clamp_min(eps), torch.zeros_like(v))


def quat_exp_torch(log_q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Torch version of :func:`biloc_core.geometry.quat_exp`: (..., 3) -> (..., 4) unit quaternions."""
    n = log_q.norm(dim=-1, keepdim=True)
    v = torch.where(n > eps, torch.sin(n) * log_q / n.clamp_min(eps), log_q)
    q = torch.cat([torch.cos(n), v], dim=-1)
    return q / q.norm(dim=-1, keepdim=True)
