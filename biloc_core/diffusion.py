"""Gaussian diffusion over poses: DiffLoc's schedule, the forward process and DDIM sampling.

Schedule (DiffLoc / PoseDiffusion "custom"): T = 100 steps, betas = linspace(1e-4, 0.1, T) in float64,
alpha_bar_t = prod_{s <= t} (1 - beta_s). The network predicts the noise eps of

    x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps,        eps ~ N(0, I).

DDIM (eta = 0) visits the timesteps int(linspace(-1, T - 1, S + 1)) from the top (S = 10: 99, 89, ..., 9) and at
every step forms x0_hat = (x_t - sqrt(1 - a_t) eps_hat) / sqrt(a_t); it moves to the next timestep with
x_next = sqrt(a_next) x0_hat + sqrt(1 - a_next) eps_hat and, at the last step, returns that step's x0_hat. DiffLoc's
loop instead returns the previous step's x0_hat at its last step, which wastes one network call; here all S calls
count. The K hypotheses of a window are sampled as one batch of B * K.

``prediction`` says what the network outputs: "eps" (DiffLoc: the noise) or "x0" (the pose itself). With "x0" the
network's output is x0_hat and the noise of the update is derived from it, eps_hat = (x_t - sqrt(a_t) x0_hat) /
sqrt(1 - a_t); the DDIM update is otherwise the same. Training then fits x0 (``Localizer.loss``): an L1 in pose
space that weighs every timestep by its pose error, where the noise L1 weighs the noisiest steps (the ones only the
frame feature can resolve) ~13x less than their pose error (t = 99 of T = 100).

``x0_clip`` = c > 0 (off by default, as in DiffLoc) clamps every step's x0_hat before it is used: the normalised
translation to [-c, c] (c training standard deviations around the training poses' mean) and each log q component
to [-pi/2, pi/2] (|log q| = arccos(q_w) <= pi/2 for q_w >= 0, so no valid rotation is cut). This is the
``clip_denoised`` safeguard of DDPM samplers: an under-trained noise predictor amplified by 1 / sqrt(a_t) (13x at
t = 99) otherwise sends the chain to poses hundreds of metres outside the map, from which it does not return.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from biloc_core.config import check_prediction as _check_values
from biloc_core.errors import ConfigError

#: eps_hat (or x0_hat, with prediction "x0") = fn(x_t (M, N, 6), t (M,) int64) -> (M, N, 6)
NoiseFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class DiffusionConfig:
    """Diffusion settings: training steps T, the linear beta range, and the DDIM / hypothesis defaults."""

    timesteps: int = 100
    beta_start: float = 1e-4
    beta_end: float = 0.1
    ddim_steps: int = 10
    hypotheses: int = 1
    x0_clip: float = 0.0
    prediction: str = "eps"

    def __post_init__(self) -> None:
        if self.timesteps < 1:
            raise ConfigError(f"diffusion timesteps must be >= 1, got {self.timesteps}")
        if not 0.0 < self.beta_start <= self.beta_end < 1.0:
            raise ConfigError(f"betas must satisfy 0 < start <= end < 1, got {self.beta_start}, {self.beta_end}")
        if not 1 <= self.ddim_steps <= self.timesteps:
            raise ConfigError(f"ddim_steps must be in [1, {self.timesteps}], got {self.ddim_steps}")
        if self.hypotheses < 1:
            raise ConfigError(f"hypotheses must be >= 1, got {self.hypotheses}")
        x0_bounds(self.x0_clip)  # validates
        check_prediction(self.prediction)

    def to_dict(self) -> dict:
        return {
            "timesteps": self.timesteps,
            "beta_start": self.beta_start,
            "beta_end": self.beta_end,
            "ddim_steps": self.ddim_steps,
            "hypotheses": self.hypotheses,
            "x0_clip": self.x0_clip,
            "prediction": self.prediction,
        }

    @classmethod
    def from_dict(cls, d: dict) -> DiffusionConfig:
        return cls(**d)  # a file written before ``prediction`` existed predicts eps (the default)


def check_prediction(prediction: str) -> str:
    """``prediction`` if it is one of ``biloc_core.config.PREDICTIONS`` (the run config's values), else a
    ConfigError."""
    return _check_values(prediction, "diffusion prediction")


def x0_bounds(clip: float) -> torch.Tensor | None:
    """The (6,) clamp bounds of ``x0_clip`` = c (see the module docstring): [c, c, c, pi/2, pi/2, pi/2]; None for
    c = 0 (off)."""
    c = float(clip)
    if not (math.isfinite(c) and c >= 0):
        raise ConfigError(f"x0_clip must be a finite number >= 0 (0 = off), got {clip}")
    if c == 0:
        return None
    return torch.tensor([c, c, c, math.pi / 2, math.pi / 2, math.pi / 2], dtype=torch.float32)


def ddim_timesteps(timesteps: int, steps: int) -> list[int]:
    """The S timesteps DDIM visits, highest first, as DiffLoc spaces them (T=100, S=10 -> 99, 89, ..., 9)."""
    if not 1 <= steps <= timesteps:
        raise ConfigError(f"DDIM steps must be in [1, {timesteps}], got {steps}")
    times = torch.linspace(-1, timesteps - 1, steps + 1).int().tolist()
    return list(reversed(times[1:]))


class DiffusionSchedule(torch.nn.Module):
    """Buffers of the schedule (float32 copies of float64 values) and the forward / reverse processes."""

    def __init__(self, timesteps: int = 100, beta_start: float = 1e-4, beta_end: float = 0.1) -> None:
        super().__init__()
        DiffusionConfig(timesteps=timesteps, beta_start=beta_start, beta_end=beta_end)  # validates
        self.timesteps = timesteps
        betas = torch.linspace(beta_start, beta_end, timesteps, dtype=torch.float64)
        alpha_bar = torch.cumprod(1.0 - betas, dim=0)
        self.register_buffer("betas", betas.float(), persistent=False)
        self.register_buffer("alpha_bar", alpha_bar.float(), persistent=False)
        self.register_buffer("sqrt_alpha_bar", alpha_bar.sqrt().float(), persistent=False)
        self.register_buffer("sqrt_one_minus_alpha_bar", (1.0 - alpha_bar).sqrt().float(), persistent=False)

    def _coef(self, table: torch.Tensor, t: torch.Tensor, ndim: int) -> torch.Tensor:
        return table[t].reshape(t.shape[0], *([1] * (ndim - 1)))

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Forward process: x_t for x0 (M, ...) at timesteps t (M,) int64 with the given noise (like x0)."""
        return (
            self._coef(self.sqrt_alpha_bar, t, x0.ndim) * x0
            + self._coef(self.sqrt_one_minus_alpha_bar, t, x0.ndim) * noise
        )

    def predict_x0(self, x_t: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """x0_hat = (x_t - sqrt(1 - a_t) eps) / sqrt(a_t), t (M,) int64."""
        return (x_t - self._coef(self.sqrt_one_minus_alpha_bar, t, x_t.ndim) * eps) / self._coef(
            self.sqrt_alpha_bar, t, x_t.ndim
        )

    def eps_from_x0(self, x_t: torch.Tensor, t: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """eps_hat = (x_t - sqrt(a_t) x0) / sqrt(1 - a_t), t (M,) int64: the noise that x0 implies at x_t."""
        return (x_t - self._coef(self.sqrt_alpha_bar, t, x_t.ndim) * x0) / self._coef(
            self.sqrt_one_minus_alpha_bar, t, x_t.ndim
        )

    def ddim_sample(
        self,
        noise_fn: NoiseFn,
        x_init: torch.Tensor,
        steps: int,
        clip: torch.Tensor | None = None,
        prediction: str = "eps",
    ) -> torch.Tensor:
        """Deterministic DDIM (eta = 0) from x_init = x_T (M, N, 6); returns the final x0_hat (M, N, 6).

        ``noise_fn`` is called exactly ``steps`` times; the last call's x0 estimate is the result. Its output is
        eps_hat (``prediction`` "eps") or x0_hat ("x0"; eps_hat then comes from :meth:`eps_from_x0` of the
        unclamped x0_hat). ``clip``: None or (6,) bounds b >= 0 (:func:`x0_bounds`): every x0 estimate is clamped
        to [-b, b] before it is used.
        """
        x0_out = check_prediction(prediction) == "x0"
        lo = hi = None
        if clip is not None:
            hi = clip.to(device=x_init.device, dtype=x_init.dtype)
            lo = -hi
        times = ddim_timesteps(self.timesteps, steps)
        x = x_init
        x0 = x_init
        m = x_init.shape[0]
        for i, time in enumerate(times):
            t = torch.full((m,), time, dtype=torch.long, device=x_init.device)
            if x0_out:
                x0 = noise_fn(x, t)
                eps = self.eps_from_x0(x, t, x0)
            else:
                eps = noise_fn(x, t)
                x0 = self.predict_x0(x, t, eps)
            if hi is not None:
                x0 = torch.clamp(x0, lo, hi)
            if i + 1 < len(times):
                t_next = torch.full((m,), times[i + 1], dtype=torch.long, device=x_init.device)
                x = self.q_sample(x0, t_next, eps)
        return x0
