"""BiLoc's auxiliary objective (paper Eq. 7-12): soft-masked feature distillation + pose-aware Sinkhorn OT.

The localization loss lives with the model (``biloc_core.models.localizer``); this module holds the auxiliary terms
the student adds while it learns from offline teacher features. The exact formulas and the reasons for every open
choice are in ``docs/objectives.md``; in short, for a batch of F unique frames:

- Z (F, Ds): the per-frame token the student's decoder sees; P(Z) (F, Dt) its image under a training-only linear
  projection to the teacher width (identity when the widths agree). Z* (F, Dt): the teacher's token of the same
  frame, standardised per channel with the teacher-feature statistics (so the L1 term is in units of one teacher
  standard deviation and lambda1 transfers between teachers).
- residual r = P(Z) - Z*; channel-wise Mahalanobis distance with one shared variance sigma^2:
  d_c^2 = mean_f r_fc^2 / sigma^2; soft mask m_c = sigmoid(d_c^2) in [0.5, 1), computed from detached values.
  sigma^2 = exp(log_var) learns by the Gaussian likelihood of the detached residual only (its minimiser is
  sigma^2 = mean r^2, so mean_c d_c^2 -> 1 and the mask keeps its spread instead of saturating at 0.5 or 1).
- L_feat = mean_{f,c} |m_c (P(Z)_fc - Z*_fc)| (``mask_form="residual"``, default) or the paper's literal
  mean |m_c P(Z)_fc - Z*_fc| (``mask_form="literal"``).
- C_ij = (1 - cos(Z*_i, P(Z)_j)) + ||t_i - t_j|| / s_t + 2 arccos|q_i . q_j| / s_r; pi = Sinkhorn(C; eps) with
  uniform marginals 1/F in the log domain, L_ot = <pi, C>, differentiated through the unrolled iterations.
- L_aux = lambda1 L_feat + lambda2 L_ot (+ the variance's likelihood term, which only moves sigma).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from biloc_core.errors import ConfigError

MASK_FORMS = ("residual", "literal")


def pose_distance(
    t_a: torch.Tensor, q_a: torch.Tensor, t_b: torch.Tensor, q_b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairwise pose distances of Eq. 11, unscaled.

    Args:
        t_a: (N, 3) translations in metres; q_a: (N, 4) unit quaternions (w, x, y, z).
        t_b: (M, 3); q_b: (M, 4).
    Returns:
        (dist_m, angle_rad): (N, M) ||t_i - t_j|| in metres and 2 arccos|q_i . q_j| in radians.
    """
    diff = t_a[:, None, :] - t_b[None, :, :]
    dist = torch.sqrt((diff * diff).sum(-1).clamp_min(0.0))
    dot = (q_a @ q_b.T).abs().clamp(0.0, 1.0)
    return dist, 2.0 * torch.arccos(dot)


def cosine_cost(z_teacher: torch.Tensor, z_student: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """1 - cos(Z*_i, Z_j): (N, D), (M, D) -> (N, M), values in [0, 2]."""
    a = z_teacher / z_teacher.norm(dim=-1, keepdim=True).clamp_min(eps)
    b = z_student / z_student.norm(dim=-1, keepdim=True).clamp_min(eps)
    return 1.0 - a @ b.T


def sinkhorn_log(
    cost: torch.Tensor,
    eps: float,
    iters: int,
    log_a: torch.Tensor | None = None,
    log_b: torch.Tensor | None = None,
) -> torch.Tensor:
    """Entropic OT plan of Eq. 12 by log-domain Sinkhorn iterations (differentiable through the iterations).

    Solves argmin_pi <pi, C> + eps sum pi log pi subject to pi 1 = a, pi^T 1 = b. With dual potentials f (N,), g (M,):
    f_i = eps log a_i - eps logsumexp_j((g_j - C_ij) / eps), g_j = eps log b_j - eps logsumexp_i((f_i - C_ij) / eps),
    log pi_ij = (f_i + g_j - C_ij) / eps. The last update is g's, so the column marginals are exact and the row
    marginals converge geometrically.

    Args:
        cost: (N, M) cost matrix (float32/64).
        eps: entropic regularisation (> 0), in cost units.
        iters: number of (f, g) update pairs (>= 1).
        log_a: (N,) log row marginals; uniform log(1/N) when None.
        log_b: (M,) log column marginals; uniform log(1/M) when None.
    Returns:
        (N, M) log transport plan.
    """
    if eps <= 0 or iters < 1:
        raise ConfigError(f"sinkhorn needs eps > 0 and iters >= 1; found eps={eps}, iters={iters}")
    n, m = cost.shape
    if log_a is None:
        log_a = torch.full((n,), -math.log(n), dtype=cost.dtype, device=cost.device)
    if log_b is None:
        log_b = torch.full((m,), -math.log(m), dtype=cost.dtype, device=cost.device)
    f = torch.zeros(n, dtype=cost.dtype, device=cost.device)
    g = torch.zeros(m, dtype=cost.dtype, device=cost.device)
    for _ in range(iters):
        f = eps * log_a - eps * torch.logsumexp((g[None, :] - cost) / eps, dim=1)
        g = eps * log_b - eps * torch.logsumexp((f[:, None] - cost) / eps, dim=0)
    return (f[:, None] + g[None, :] - cost) / eps


def plan_entropy(log_plan: torch.Tensor) -> torch.Tensor:
    """Entropy -sum pi log pi (nats) of a plan given as its log: log N for a permutation/N, 2 log N if uniform."""
    plan = log_plan.exp()
    return -(plan * log_plan).sum()


@dataclass
class AuxiliaryTerms:
    """What one evaluation of the auxiliary objective returns (scalars are 0-d tensors).

    total: lambda1 * feat + lambda2 * ot + var_nll (the differentiable loss to add).
    feat: soft-masked L1; ot: <pi, C>; var_nll: likelihood term that trains only the shared variance.
    plan_entropy: entropy of pi (nats); mask: (Dt,) the soft mask m (detached).
    cost_feature / cost_pose: plan-weighted means of the two cost parts (detached), to see which one drives pi.
    """

    total: torch.Tensor
    feat: torch.Tensor
    ot: torch.Tensor
    var_nll: torch.Tensor
    plan_entropy: torch.Tensor
    mask: torch.Tensor
    cost_feature: torch.Tensor
    cost_pose: torch.Tensor
    sigma2: torch.Tensor


class AuxiliaryObjective(nn.Module):
    """lambda1 ||m (.) P(Z) - Z*||_1 + lambda2 <Sinkhorn(C), C> over the unique frames of a batch.

    Holds the training-only projection P (Linear(student_dim, teacher_dim), identity when equal) and the shared
    log-variance of the soft mask. Neither is part of the deployed model.

    Args:
        student_dim: width Ds of the student's frame token.
        teacher_dim: width Dt of the teacher's frame token.
        lambda1, lambda2: weights of the feature and structure terms (paper: 0.8, 0.05).
        mask_form: "residual" (m weights the residual, default) or "literal" (the paper's m (.) Z - Z*).
        sinkhorn_eps: entropic regularisation in cost units.
        sinkhorn_iters: Sinkhorn iteration pairs.
        pose_scale_m: metres that count as one cost unit in d_pose (s_t).
        pose_scale_deg: degrees of rotation that count as one cost unit in d_pose (s_r).
        unrolled: True differentiates through the Sinkhorn iterations; False detaches the plan (envelope gradient).
        init_log_var: initial log sigma^2.
    """

    def __init__(
        self,
        student_dim: int,
        teacher_dim: int,
        lambda1: float = 0.8,
        lambda2: float = 0.05,
        mask_form: str = "residual",
        sinkhorn_eps: float = 0.1,
        sinkhorn_iters: int = 50,
        pose_scale_m: float = 10.0,
        pose_scale_deg: float = 30.0,
        unrolled: bool = True,
        init_log_var: float = 0.0,
    ) -> None:
        super().__init__()
        if mask_form not in MASK_FORMS:
            raise ConfigError(f"mask_form must be one of {MASK_FORMS}; found {mask_form!r}")
        if pose_scale_m <= 0 or pose_scale_deg <= 0:
            raise ConfigError(f"pose scales must be > 0; found {pose_scale_m} m, {pose_scale_deg} deg")
        self.student_dim = int(student_dim)
        self.teacher_dim = int(teacher_dim)
        self.lambda1 = float(lambda1)
        self.lambda2 = float(lambda2)
        self.mask_form = mask_form
        self.sinkhorn_eps = float(sinkhorn_eps)
        self.sinkhorn_iters = int(sinkhorn_iters)
        self.pose_scale_m = float(pose_scale_m)
        self.pose_scale_rad = math.radians(float(pose_scale_deg))
        self.unrolled = bool(unrolled)
        if self.student_dim == self.teacher_dim:
            self.projection: nn.Module = nn.Identity()
        else:
            self.projection = nn.Linear(self.student_dim, self.teacher_dim)
        self.log_var = nn.Parameter(torch.tensor(float(init_log_var)))

    def soft_mask(self, residual: torch.Tensor) -> torch.Tensor:
        """m_c = sigmoid(mean_f r_fc^2 / sigma^2) from a detached residual (F, Dt) -> (Dt,) in [0.5, 1)."""
        d2 = residual.detach().pow(2).mean(0) / self.log_var.detach().exp()
        return torch.sigmoid(d2)

    def forward(self, z: torch.Tensor, z_star: torch.Tensor, t: torch.Tensor, q: torch.Tensor) -> AuxiliaryTerms:
        """Evaluate the objective.

        Args:
            z: (F, Ds) student frame tokens (the decoder's input features), one row per unique frame.
            z_star: (F, Dt) standardised teacher tokens of the same frames.
            t: (F, 3) ground-truth translations in metres (any common origin); q: (F, 4) unit quaternions (w,x,y,z).
        Returns:
            :class:`AuxiliaryTerms`.
        """
        if z.ndim != 2 or z.shape[1] != self.student_dim or z_star.shape != (z.shape[0], self.teacher_dim):
            raise ConfigError(
                f"expected z (F, {self.student_dim}) and z_star (F, {self.teacher_dim}); "
                f"found {tuple(z.shape)} and {tuple(z_star.shape)}"
            )
        dtype = torch.promote_types(z.dtype, torch.float32)  # bf16 tokens -> fp32; fp64 stays fp64
        pz = self.projection(z.to(dtype))
        zs = z_star.to(dtype)
        residual = pz - zs
        mask = self.soft_mask(residual)
        if self.mask_form == "residual":
            feat = (mask * residual).abs().mean()
        else:
            feat = (mask * pz - zs).abs().mean()
        # Shared variance: Gaussian NLL of the detached residual, gradient only to log_var.
        r2 = residual.detach().pow(2).mean()
        var_nll = 0.5 * (r2 * torch.exp(-self.log_var) + self.log_var)

        c_feat = cosine_cost(zs, pz)
        with torch.no_grad():
            dist_m, ang = pose_distance(t.to(dtype), q.to(dtype), t.to(dtype), q.to(dtype))
            c_pose = dist_m / self.pose_scale_m + ang / self.pose_scale_rad
        cost = c_feat + c_pose
        log_plan = sinkhorn_log(cost if self.unrolled else cost.detach(), self.sinkhorn_eps, self.sinkhorn_iters)
        plan = log_plan.exp()
        ot = (plan * cost).sum()
        total = self.lambda1 * feat + self.lambda2 * ot + var_nll
        with torch.no_grad():
            ent = plan_entropy(log_plan)
            cf = (plan * c_feat).sum()
            cp = (plan * c_pose).sum()
        return AuxiliaryTerms(
            total=total,
            feat=feat,
            ot=ot,
            var_nll=var_nll,
            plan_entropy=ent,
            mask=mask,
            cost_feature=cf,
            cost_pose=cp,
            sigma2=self.log_var.detach().exp(),
        )


def aux_active(epoch: int, stop_epoch: int) -> bool:
    """Whether the auxiliary gradient reaches the backbone in ``epoch`` (0-based): epochs 0..stop_epoch-1 do.

    The paper stops it "after the 80th epoch" of 200: stop_epoch = 80 gives 80 epochs with the auxiliary gradient.
    """
    return epoch < stop_epoch


def stop_epoch_for(epochs: int, stop_fraction: float) -> int:
    """round(stop_fraction * epochs): 0.4 of 200 epochs -> 80."""
    if not 0.0 <= stop_fraction <= 1.0:
        raise ConfigError(f"stop_fraction must lie in [0, 1]; found {stop_fraction}")
    return int(round(stop_fraction * epochs))


def standardize_teacher(z_star: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """(F, Dt) teacher tokens -> (z* - mean) / std with the per-channel statistics of the training frames."""
    return (z_star - mean) / std.clamp_min(1e-6)
