"""The full localizer: a frame encoder (backbone) + the pose denoiser + the diffusion schedule.

Online use encodes each scan ONCE (``encode``) and decodes a window of three cached features (``decode``): frames
oldest -> newest, the newest frame's pose is the output. Training uses ``loss`` (DiffLoc's: L1 between predicted
and true noise over all frames + L1 between their frame-to-frame differences; with ``prediction`` "x0" the same
two L1 terms on the predicted and true poses, :mod:`biloc_core.diffusion`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from biloc_core.diffusion import DiffusionSchedule, check_prediction, x0_bounds
from biloc_core.errors import ConfigError
from biloc_core.geometry import POSE_DIM
from biloc_core.models.denoiser import PoseDenoiser
from biloc_core.models.poses import PoseStats
from biloc_core.window_rule import WINDOW


class Localizer(nn.Module):
    """backbone: (N, C, H, W) -> (N, D) with attribute ``feature_dim``; denoiser: :class:`PoseDenoiser`.

    ``ddim_steps`` and ``hypotheses`` are the decode defaults (10 / 1 for Oxford, 15 for NCLT); ``x0_clip`` the
    DDIM x0 clamp (0 = off; :mod:`biloc_core.diffusion`); ``prediction`` what the denoiser outputs ("eps", DiffLoc,
    or "x0"). ``pose_stats`` (set by training or by loading a model file) de-normalises the decoded poses.
    """

    def __init__(
        self,
        backbone: nn.Module,
        denoiser: PoseDenoiser,
        schedule: DiffusionSchedule,
        ddim_steps: int = 10,
        hypotheses: int = 1,
        x0_clip: float = 0.0,
        prediction: str = "eps",
    ) -> None:
        super().__init__()
        self.backbone = backbone
        self.denoiser = denoiser
        self.schedule = schedule
        self.ddim_steps = int(ddim_steps)
        self.hypotheses = int(hypotheses)
        self.x0_clip = float(x0_clip)
        self.prediction = check_prediction(prediction)
        self.pose_stats: PoseStats | None = None

    @property
    def feature_dim(self) -> int:
        return int(self.denoiser.feature_dim)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """One feature per frame: images (N, C, H, W) normalised range images -> (N, D)."""
        return self.backbone(images)

    def decode_window(
        self,
        features: torch.Tensor,
        steps: int | None = None,
        k: int | None = None,
        generator: torch.Generator | None = None,
        x_init: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """DDIM-decode the poses of all frames: features (B, 3, D) -> normalised poses (B, K, 3, 6).

        The K hypotheses of every window run as one batch of B * K from x_T ~ N(0, I) drawn with ``generator`` (on
        the features' device), or from ``x_init`` (B, K, 3, 6) when given (e.g. an oracle test).
        """
        steps = self.ddim_steps if steps is None else int(steps)
        z, x = self.window_start(features, k, generator, x_init)
        x0 = self.schedule.ddim_sample(
            lambda xt, t: self.denoiser(xt, t, z), x, steps, x0_bounds(self.x0_clip), self.prediction
        )
        return x0.reshape(features.shape[0], -1, WINDOW, POSE_DIM)

    def window_start(
        self,
        features: torch.Tensor,
        k: int | None = None,
        generator: torch.Generator | None = None,
        x_init: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Checked inputs of a window decode: (z (B*K, 3, D) features repeated per hypothesis, x_T (B*K, 3, 6)).

        x_T ~ N(0, I) drawn with ``generator`` on the features' device, or ``x_init`` (B, K, 3, 6) reshaped; every
        decode (this module's and the deploy runtime's) starts here, so they draw the same x_T.
        """
        k = self.hypotheses if k is None else int(k)
        if features.ndim != 3 or features.shape[1] != WINDOW or features.shape[2] != self.feature_dim:
            raise ConfigError(
                f"expected window features (B, {WINDOW}, {self.feature_dim}), got {tuple(features.shape)}"
            )
        if k < 1:
            raise ConfigError(f"hypotheses k must be >= 1, got {k}")
        b = features.shape[0]
        z = features.repeat_interleave(k, dim=0)  # (B*K, 3, D)
        if x_init is None:
            x = torch.randn(
                (b * k, WINDOW, POSE_DIM), generator=generator, device=features.device, dtype=features.dtype
            )
        else:
            if tuple(x_init.shape) != (b, k, WINDOW, POSE_DIM):
                raise ConfigError(f"x_init must be {(b, k, WINDOW, POSE_DIM)}, got {tuple(x_init.shape)}")
            x = x_init.reshape(b * k, WINDOW, POSE_DIM)
        return z, x

    def decode(
        self,
        features: torch.Tensor,
        steps: int | None = None,
        k: int | None = None,
        generator: torch.Generator | None = None,
        x_init: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Normalised pose hypotheses of the NEWEST frame: features (B, 3, D) -> (B, K, 6) [t_norm, log q]."""
        return self.decode_window(features, steps, k, generator, x_init)[:, :, -1]

    def forward(self, images: torch.Tensor, steps: int | None = None, k: int | None = None) -> torch.Tensor:
        """images (B, 3, C, H, W) -> (B, K, 6): encode the three frames, decode the newest frame's pose."""
        b = images.shape[0]
        feats = self.encode(images.flatten(0, 1)).reshape(b, WINDOW, -1)
        return self.decode(feats, steps, k)

    def window_features(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, C, H, W) -> features (B, 3, D), frames encoded independently with shared weights."""
        if images.ndim != 5 or images.shape[1] != WINDOW:
            raise ConfigError(f"expected window images (B, {WINDOW}, C, H, W), got {tuple(images.shape)}")
        b = images.shape[0]
        return self.encode(images.flatten(0, 1)).reshape(b, WINDOW, -1)

    def loss(
        self,
        batch: Mapping[str, torch.Tensor],
        noise_samples: int = 1,
        generator: torch.Generator | None = None,
        timesteps: Sequence[int] | None = None,
        noise_scale: float = 0.0,
    ) -> dict[str, torch.Tensor]:
        """DiffLoc's loss on a batch of windows.

        ``batch``: "poses" (B, 3, 6) normalised [t_norm, log q] and either "images" (B, 3, C, H, W) or "features"
        (B, 3, D) (precomputed with :meth:`encode`, e.g. to encode each distinct frame once). With
        ``noise_samples`` = S every window is diffused S times (independent t and noise) per encoder pass.
        t is drawn uniformly from [0, T) (DiffLoc) or, with ``timesteps``, uniformly from those values (e.g. the
        DDIM schedule's, to fit exactly the steps a decode visits; a value listed n times is drawn n times as often).
        ``noise_scale`` = c > 0 widens the noise: every diffused sample's eps ~ N(0, I) is multiplied by its own
        (1 + c u), u ~ U[0, 1), and the network must predict that scaled noise (the true noise of its x_t). This
        counters DDIM's exposure bias (cf. DDPM-IP, Ning et al. 2023): along a 10-step chain the x0 errors of the
        early steps reappear as extra noise in x_t, which the network then meets outside the N(0, I) it was trained
        on. The exact noise predictor of a pose that the features determine is the same for any noise scale.
        c = 0 (default) is DiffLoc's loss and draws nothing extra.
        Returns {"loss", "noise_l1" (or "x0_l1"), "delta_l1", "features" (B, 3, D)}:
        loss = mean|eps_hat - eps| + mean|diff(eps_hat) - diff(eps)| (frame-to-frame differences along the window);
        with ``prediction`` "x0" the same on the output x0_hat and the true x0 (:meth:`target`).
        """
        poses = batch["poses"]
        feats = batch["features"] if "features" in batch else self.window_features(batch["images"])
        if poses.ndim != 3 or poses.shape[1:] != (WINDOW, POSE_DIM) or poses.shape[0] != feats.shape[0]:
            raise ConfigError(f"expected poses ({feats.shape[0]}, {WINDOW}, {POSE_DIM}), got {tuple(poses.shape)}")
        s = int(noise_samples)
        x0 = poses.to(feats.dtype).repeat_interleave(s, dim=0)
        z = feats.repeat_interleave(s, dim=0)
        m = x0.shape[0]
        if timesteps is None:
            t = torch.randint(0, self.schedule.timesteps, (m,), generator=generator, device=x0.device)
        else:
            choices = torch.as_tensor(list(timesteps), dtype=torch.long, device=x0.device)
            if choices.numel() == 0 or int(choices.min()) < 0 or int(choices.max()) >= self.schedule.timesteps:
                raise ConfigError(f"timesteps must lie in [0, {self.schedule.timesteps}), got {list(timesteps)}")
            t = choices[torch.randint(0, choices.numel(), (m,), generator=generator, device=x0.device)]
        noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
        if noise_scale < 0:
            raise ConfigError(f"noise_scale must be >= 0, got {noise_scale}")
        if noise_scale > 0:
            u = torch.rand((m, 1, 1), generator=generator, device=x0.device, dtype=x0.dtype)
            noise = noise * (1.0 + float(noise_scale) * u)
        out = self.denoiser(self.schedule.q_sample(x0, t, noise), t, z)
        name, target = self.target(x0, noise)
        target_l1 = F.l1_loss(out, target)
        delta_l1 = F.l1_loss(out[:, 1:] - out[:, :-1], target[:, 1:] - target[:, :-1])
        return {"loss": target_l1 + delta_l1, name: target_l1, "delta_l1": delta_l1, "features": feats}

    def target(self, x0: torch.Tensor, noise: torch.Tensor) -> tuple[str, torch.Tensor]:
        """What the denoiser is trained to output for clean poses x0 diffused with ``noise`` (both (M, 3, 6)), and
        the name its L1 is logged under: ("noise_l1", noise) for prediction "eps", ("x0_l1", x0) for "x0"."""
        return ("x0_l1", x0) if self.prediction == "x0" else ("noise_l1", noise)

    # --- pose (de)normalisation -------------------------------------------------------------------------------

    def _stats(self) -> PoseStats:
        if self.pose_stats is None:
            raise ConfigError("the localizer has no pose statistics (set .pose_stats or load a model file)")
        return self.pose_stats

    def normalize_poses(self, t: np.ndarray, q: np.ndarray) -> torch.Tensor:
        """t (..., 3) metres float64, q (..., 4) (w, x, y, z) -> float32 tensor (..., 6) [t_norm, log q]."""
        return torch.from_numpy(self._stats().encode(t, q).astype(np.float32))

    def denormalize_poses(self, poses: torch.Tensor | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 6) normalised -> (t (..., 3) metres float64, q (..., 4) unit, w >= 0)."""
        x = poses.detach().cpu().double().numpy() if isinstance(poses, torch.Tensor) else np.asarray(poses)
        return self._stats().decode(x)
