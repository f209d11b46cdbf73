"""The training objective and step: DiffLoc's localization loss with given timesteps and noise, its timestep
weighting, the per-window noise draws, and :class:`TrainModule` (the localizer plus the training-only auxiliary
objective and pose head, as one module for DDP). The loop that drives them is :func:`biloc_core.train.train`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from biloc_core.config import LOSS_WEIGHTINGS
from biloc_core.errors import ConfigError
from biloc_core.geometry import POSE_DIM
from biloc_core.models.localizer import Localizer
from biloc_core.objectives import AuxiliaryObjective
from biloc_core.seeding import mix_seed
from biloc_core.window_rule import WINDOW


class _GradGate(torch.autograd.Function):
    """Identity forward; backward multiplies the gradient by ``factor`` (0 cuts the auxiliary path to the backbone)."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, factor: float) -> torch.Tensor:
        ctx.factor = factor
        return x.view_as(x)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        return grad * ctx.factor, None


def window_noise(
    seed: int, epoch: int, window_ids: np.ndarray, timesteps: int, noise_scale: float = 0.0, samples: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-window diffusion timesteps (B * S,) int64 and noise (B * S, 3, 6), window-major, from one generator per
    window: S = ``samples`` independent (t, noise) draws of each window (S = 1: the first draw alone).

    Seeded by (seed, epoch, window id), so a window gets the same draws whatever batch or rank it lands in.
    ``noise_scale`` = c > 0 multiplies each draw's noise by (1 + c u), u ~ U[0, 1) from the same generator (drawn
    after that draw's t and noise, so c = 0 gives the same draws as before the option existed); see
    ``train.noise_scale``.
    """
    if noise_scale < 0:
        raise ConfigError(f"train.noise_scale must be >= 0, got {noise_scale}")
    if samples < 1:
        raise ConfigError(f"train.noise_samples must be >= 1, got {samples}")
    ts, noise = [], []
    for w in window_ids:
        g = torch.Generator().manual_seed(mix_seed(seed, epoch, int(w)))
        for _ in range(samples):
            ts.append(torch.randint(0, timesteps, (1,), generator=g))
            n = torch.randn((1, WINDOW, POSE_DIM), generator=g)
            if noise_scale > 0:
                n = n * (1.0 + noise_scale * torch.rand((1,), generator=g))
            noise.append(n)
    return torch.cat(ts), torch.cat(noise)


def timestep_weights(model: Localizer, t: torch.Tensor, weighting: str) -> torch.Tensor | None:
    """Per-sample loss weights (M,) of timesteps t (M,), or None for "uniform" (DiffLoc).

    "x0_floor": w_t = max(1, sqrt((1 - a_t) / a_t)). An L1 error of the predicted noise is an L1 error of the
    implied x0 estimate divided by sqrt((1 - a_t) / a_t) (x0_hat = (x_t - sqrt(1 - a_t) eps_hat) / sqrt(a_t)), so
    the uniform loss weighs the noisiest steps, where only the frame feature can tell where the pose is, ~13x less
    than their x0 error (t = 99 of T = 100): a fresh decoder learns the pose prior from x_t and ignores the
    feature. The floor keeps the uniform weight where the noise is below the signal (a_t >= 1/2) and weighs the
    other steps by their x0-space error (at most 13.3 at t = 99; min-SNR weighting's counterpart for the noisy end).
    """
    if weighting == "uniform":
        return None
    if weighting != "x0_floor":
        raise ConfigError(f"train.loss_weighting must be one of {LOSS_WEIGHTINGS}; found {weighting!r}")
    if model.prediction == "x0":
        raise ConfigError("train.loss_weighting x0_floor is for a noise loss; a model predicting x0 needs uniform")
    a = model.schedule.alpha_bar[t]
    return torch.sqrt((1.0 - a) / a).clamp_min(1.0)


def localization_loss(
    model: Localizer,
    feats: torch.Tensor,
    poses: torch.Tensor,
    t: torch.Tensor,
    noise: torch.Tensor,
    weighting: str = "uniform",
) -> dict[str, torch.Tensor]:
    """DiffLoc's loss with given timesteps and noise (``Localizer.loss`` draws its own; the two agree, tested).

    feats (B, 3, D), poses (B, 3, 6) normalised, t (B * S,) int64, noise (B * S, 3, 6): S draws per window,
    window-major (``window_noise``); every draw counts alike. ``weighting``: :data:`LOSS_WEIGHTINGS`
    (:func:`timestep_weights`); "uniform" is DiffLoc's loss exactly, otherwise every sample's two L1 terms are
    multiplied by its weight (the mean over samples is then a weighted sum divided by the sample count).
    """
    s = t.shape[0] // max(feats.shape[0], 1)
    if s < 1 or t.shape[0] != s * feats.shape[0] or noise.shape[0] != t.shape[0] or poses.shape[0] != feats.shape[0]:
        raise ConfigError(
            f"expected t and noise of B * S rows for B = {feats.shape[0]} windows; got {tuple(t.shape)}, "
            f"{tuple(noise.shape)}, poses {tuple(poses.shape)}"
        )
    if s > 1:
        feats, poses = feats.repeat_interleave(s, dim=0), poses.repeat_interleave(s, dim=0)
    x0 = poses.to(feats.dtype)
    w = timestep_weights(model, t, weighting)
    out = model.denoiser(model.schedule.q_sample(x0, t, noise.to(x0.dtype)), t, feats).float()
    name, target = model.target(x0.float(), noise.float())
    if w is None:
        target_l1 = F.l1_loss(out, target)
        delta_l1 = F.l1_loss(out[:, 1:] - out[:, :-1], target[:, 1:] - target[:, :-1])
        return {"loss": target_l1 + delta_l1, name: target_l1, "delta_l1": delta_l1}
    per_target = (out - target).abs().mean(dim=(1, 2))
    per_delta = ((out[:, 1:] - out[:, :-1]) - (target[:, 1:] - target[:, :-1])).abs().mean(dim=(1, 2))
    w = w.to(per_target)
    loss = (w * (per_target + per_delta)).mean()
    # the unweighted terms are logged as before, so runs with and without weighting compare
    return {"loss": loss, name: per_target.mean().detach(), "delta_l1": per_delta.mean().detach()}


class TrainModule(nn.Module):
    """The localizer plus the training-only auxiliary objective, as one module for DDP.

    ``forward`` takes the distinct frames of a batch and returns the losses; the gradient norms entering the
    backbone's token from the localization and the auxiliary terms are recorded by hooks during backward
    (``grad_norms``), the auxiliary one after the gate (0 after the stop epoch).
    """

    def __init__(
        self,
        model: Localizer,
        aux: AuxiliaryObjective | None = None,
        weighting: str = "uniform",
        pose_head_weight: float = 0.0,
    ) -> None:
        super().__init__()
        self.model = model
        self.aux = aux
        self.weighting = weighting
        self.pose_head_weight = float(pose_head_weight)
        # training-only: regresses each frame's normalised pose (6,) from its feature (train.pose_head_weight)
        self.pose_head = nn.Linear(model.feature_dim, 6) if self.pose_head_weight > 0 else None
        self.grad_norms: dict[str, torch.Tensor] = {}

    def forward(
        self,
        images: torch.Tensor,
        inverse: torch.Tensor,
        poses: torch.Tensor,
        t: torch.Tensor,
        noise: torch.Tensor,
        z_star: torch.Tensor | None = None,
        t_frames: torch.Tensor | None = None,
        q_frames: torch.Tensor | None = None,
        aux_gate: float = 1.0,
        frame_poses: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """images (U, 5, H, W) distinct frames; inverse (B, 3) rows of ``images`` per window; poses (B, 3, 6);
        t (B * S,), noise (B * S, 3, 6) (S draws per window, see ``localization_loss``); z_star (U, Dt),
        t_frames (U, 3) metres, q_frames (U, 4) for the auxiliary terms; frame_poses (U, 6) normalised poses of
        the distinct frames, the pose head's targets (needed when it exists)."""
        z = self.model.encode(images)  # (U, D)
        self.grad_norms = {}
        z_loc = z.view_as(z)
        if z_loc.requires_grad:
            z_loc.register_hook(self._recorder("loc"))
        feats = z_loc[inverse]  # (B, 3, D)
        out = localization_loss(self.model, feats, poses, t, noise, self.weighting)
        if self.pose_head is not None:
            if frame_poses is None or frame_poses.shape != (z.shape[0], 6):
                got = None if frame_poses is None else tuple(frame_poses.shape)
                raise ConfigError(f"the pose head needs frame_poses of shape ({z.shape[0]}, 6); got {got}")
            out["pose_l1"] = F.l1_loss(self.pose_head(z).float(), frame_poses.float())
        if self.aux is not None and z_star is not None:
            z_aux = _GradGate.apply(z, float(aux_gate))
            if z_aux.requires_grad:
                z_aux.register_hook(self._recorder("aux", scale=float(aux_gate)))
            terms = self.aux(z_aux, z_star, t_frames, q_frames)
            out["aux_total"] = terms.total
            out["aux_feat"] = terms.feat.detach()
            out["aux_ot"] = terms.ot.detach()
            out["aux_var_nll"] = terms.var_nll.detach()
            out["plan_entropy"] = terms.plan_entropy
            out["plan_entropy_rel"] = (terms.plan_entropy - math.log(z.shape[0])) / max(math.log(z.shape[0]), 1e-9)
            out["ot_cost_feature"] = terms.cost_feature
            out["ot_cost_pose"] = terms.cost_pose
            out["mask_mean"] = terms.mask.mean()
            out["mask_std"] = terms.mask.std(unbiased=False)
            out["mask_min"] = terms.mask.min()
            out["mask_max"] = terms.mask.max()
            out["sigma2"] = terms.sigma2
            out["total"] = out["loss"] + terms.total
        else:
            out["total"] = out["loss"]
        if "pose_l1" in out:
            out["total"] = out["total"] + self.pose_head_weight * out["pose_l1"]
        return out

    def _recorder(self, name: str, scale: float = 1.0) -> Callable[[torch.Tensor], None]:
        def hook(grad: torch.Tensor) -> None:
            self.grad_norms[name] = grad.detach().float().norm() * scale

        return hook
