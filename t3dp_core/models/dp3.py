"""Stage III: the language-conditioned 3D Diffusion Policy (DP3 with a pooled language condition).

The policy encodes each of the ``n_obs_steps`` observation steps (a point cloud and the proprioceptive state)
into a compact 3D feature, flattens the steps into one global condition, appends the frozen pooled language
embedding ``c_l`` of the instruction, and denoises a ``horizon``-long action sequence with a FiLM-conditioned
1-D U-Net (:class:`~t3dp_core.models.unet1d.ConditionalUnet1D`) under a DDIM scheduler.

The DDIM scheduler (:mod:`t3dp_core.models.ddim`), the learning-rate schedule (:func:`build_lr_scheduler`) and
the EMA (:mod:`t3dp_core.models.ema`) are our own small implementations of what DP3 takes from diffusers,
with the same numbers (``tests/test_ddim.py`` compares them with diffusers, a dev-only dependency): importing
diffusers cost 7-13 s in every process that loads a policy.

Units and normalisation (the caller's job):

* ``point_cloud`` (B, n_obs, num_points, 3): xyz in metres in the robot base frame, **not** normalised
  (as in DP3, the encoder sees raw metric coordinates).
* ``state`` (B, n_obs, 7) and ``action`` (B, horizon, 7): joint1..joint6 [rad] + gripper opening [m]
  (see :mod:`t3dp_core.robot`), **normalised by the caller** to [-1, 1]. Sampled actions are in the same
  normalised space (``clip_sample`` keeps them in [-1, 1]); the caller un-normalises them.
* ``cond`` (B, cond_dim): the pooled language embedding ``c_l`` from the frozen text encoder (256 for the
  aligned encoders, 384 for raw MiniLM); omitted / ``None`` for the language-free DP3 baseline (cond_dim 0).

Note on the training target: the paper's Eq. for :math:`\\mathcal{L}_{policy}` is written as noise
prediction, while DP3's released configs use ``prediction_type="sample"`` (the network predicts the clean
action sequence). ``DP3Config.prediction_type`` selects either; the default is DP3's ``"sample"``, and the loss
is the MSE to the target implied by it (sample -> clean actions, epsilon -> the added noise,
v_prediction -> the velocity), exactly as DP3's code does.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from t3dp_core.kinematics.piper import tool_position
from t3dp_core.models.ddim import DDIMScheduler
from t3dp_core.models.ema import EMA
from t3dp_core.models.pointpool import max_pool_mlp
from t3dp_core.models.unet1d import ConditionalUnet1D
from t3dp_core.robot import ACTION_DIM, STATE_DIM

__all__ = [
    "DP3Config",
    "PolicyTrainConfig",
    "PRESETS",
    "make_config",
    "DP3PointEncoder",
    "DP3ObsEncoder",
    "DP3Policy",
    "build_noise_scheduler",
    "build_optimizer",
    "build_lr_scheduler",
    "build_ema",
    "LR_SCHEDULES",
    "lr_lambda",
    "POINT_FRAMES",
    "point_features",
]

_PREDICTION_TYPES = ("sample", "epsilon", "v_prediction")
#: :attr:`DP3Config.point_frame` values -> channels per point.
POINT_FRAMES: dict[str, int] = {"base": 3, "base+tool": 6}


def point_features(points: np.ndarray, state: np.ndarray, point_frame: str, *, tool: np.ndarray | None = None) -> np.ndarray:
    """The point encoder's input for ``point_frame``: (..., N, 3) points [m, base_link] and (..., 7) joint states
    -> (..., N, 3) for ``"base"``, (..., N, 6) for ``"base+tool"`` (xyz ++ xyz - tool point; ``tool`` (..., 3) [m]
    may be given precomputed, else it is the forward kinematics of ``state``). float32."""
    points = np.asarray(points, np.float32)
    if point_frame == "base":
        return points
    if point_frame not in POINT_FRAMES:
        raise ValueError(f"point_frame must be one of {tuple(POINT_FRAMES)}, got {point_frame!r}")
    if tool is None:
        st = np.asarray(state, np.float64)
        tool = tool_position(st.reshape(-1, st.shape[-1])).reshape(*st.shape[:-1], 3)
    rel = points - np.asarray(tool, np.float32)[..., None, :]
    return np.concatenate([points, rel], axis=-1)


#: The learning-rate schedules :func:`build_lr_scheduler` knows (names and formulas as diffusers' ``get_scheduler``).
LR_SCHEDULES = ("cosine", "linear", "constant_with_warmup", "constant")


@dataclass(frozen=True)
class DP3Config:
    """Architecture and diffusion settings of the stage-III policy (YAML friendly: str/int/float/bool/tuple).

    Attributes:
        horizon: length of the predicted action sequence (16 in the paper).
        n_obs_steps: observation steps conditioning the policy (2).
        obs_stride: control periods between consecutive observation steps (1 = DP3's consecutive frames). A
            stride that spans a gripper action (8 = 0.8 s at 10 Hz) tells "just closed on the object" (open
            one stride ago) from "lowered at the target, about to release" (higher one stride ago): states that
            look the same in two consecutive frames (docs/results.md, session 10).
        n_action_steps: actions executed per chunk (8), starting at index ``n_obs_steps - 1``.
        action_dim / state_dim: 7 each for the PiPer (6 joints [rad] + gripper [m]).
        num_points: points per cloud (512).
        point_frame: what each point carries into the point encoder: ``"base"`` (xyz [m, base_link], DP3) or
            ``"base+tool"`` (xyz ++ xyz minus the tool point of the observation's joint state, through the
            forward kinematics: where things are relative to the gripper, which a grasp has to correct;
            :func:`point_features`).
        cond_dim: size of the pooled language condition; 0 = language-free DP3 baseline,
            256 = aligned encoders, 384 = raw MiniLM.
        point_feat_dim / state_feat_dim: per-step point and state features (64 each).
        diffusion_step_embed_dim: diffusion-step embedding width (128).
        down_dims: U-Net channel widths per level.
        kernel_size / n_groups: Conv1d kernel (5) and GroupNorm groups (8).
        num_train_timesteps / num_inference_steps: DDIM training steps (100) and sampling steps (10).
        beta_schedule / clip_sample / prediction_type: DDIM settings (DP3 defaults).
    """

    horizon: int = 16
    n_obs_steps: int = 2
    obs_stride: int = 1
    n_action_steps: int = 8
    action_dim: int = ACTION_DIM
    state_dim: int = STATE_DIM
    num_points: int = 512
    point_frame: str = "base"
    cond_dim: int = 256
    point_feat_dim: int = 64
    state_feat_dim: int = 64
    diffusion_step_embed_dim: int = 128
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    prediction_type: str = "sample"
    #: Centre the language condition on the training instructions' mean and scale it by one gain so its
    #: per-dimension RMS spread about that mean is 1 (buffers ``cond_shift``, ``cond_gain``, set by stage III from
    #: the training conditions; one gain keeps the condition's geometry). A text side whose instructions differ
    #: by a few percent of its norm (frozen MiniLM: spread 0.55 about a mean of norm 5.3 on reach) then reaches
    #: the FiLM layers at the scale the oracle's condition has, instead of as a small perturbation of a constant.
    #: False (default): the condition as given (every bundle before session 22).
    cond_standardize: bool = False

    def __post_init__(self) -> None:
        positive = ("horizon", "n_obs_steps", "obs_stride", "n_action_steps", "action_dim", "state_dim", "num_points",
                    "point_feat_dim", "state_feat_dim", "diffusion_step_embed_dim", "kernel_size", "n_groups",
                    "num_train_timesteps", "num_inference_steps")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"DP3Config.{name} must be >= 1, got {getattr(self, name)}")
        if self.cond_dim < 0:
            raise ValueError(f"DP3Config.cond_dim must be >= 0, got {self.cond_dim}")
        if not self.down_dims:
            raise ValueError("DP3Config.down_dims must not be empty")
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"DP3Config.down_dims {self.down_dims} must be multiples of n_groups {self.n_groups}")
        multiple = 2 ** (len(self.down_dims) - 1)
        if self.horizon % multiple:
            raise ValueError(
                f"DP3Config.horizon {self.horizon} must be a multiple of {multiple} for {len(self.down_dims)} U-Net levels"
            )
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"DP3Config: n_obs_steps - 1 + n_action_steps = {self.n_obs_steps - 1 + self.n_action_steps} "
                f"exceeds horizon {self.horizon}"
            )
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError("DP3Config.num_inference_steps must not exceed num_train_timesteps")
        if self.point_frame not in POINT_FRAMES:
            raise ValueError(f"DP3Config.point_frame must be one of {tuple(POINT_FRAMES)}, got {self.point_frame!r}")
        if self.prediction_type not in _PREDICTION_TYPES:
            raise ValueError(f"DP3Config.prediction_type must be one of {_PREDICTION_TYPES}, got {self.prediction_type!r}")

    @property
    def point_channels(self) -> int:
        """Values per point into the point encoder: 3 (``base``) or 6 (``base+tool``)."""
        return POINT_FRAMES[self.point_frame]

    @property
    def obs_feature_dim(self) -> int:
        """Per-step observation feature: point feature ++ state feature (128)."""
        return self.point_feat_dim + self.state_feat_dim

    @property
    def global_cond_dim(self) -> int:
        """U-Net global condition: n_obs_steps * obs_feature_dim + cond_dim (256 + cond_dim by default)."""
        return self.n_obs_steps * self.obs_feature_dim + self.cond_dim


@dataclass(frozen=True)
class PolicyTrainConfig:
    """Optimiser, learning-rate schedule and EMA of stage III (DP3 defaults).

    Kept apart from :class:`DP3Config` because it does not change the network or a checkpoint's meaning.
    Epochs and batch size belong to the training loop's own config.
    """

    lr: float = 1.0e-4
    betas: tuple[float, float] = (0.95, 0.999)
    eps: float = 1.0e-8
    weight_decay: float = 1.0e-6
    #: One of :data:`LR_SCHEDULES` (``cosine``, ``linear``, ``constant_with_warmup``, ``constant``).
    lr_scheduler: str = "cosine"
    lr_warmup_steps: int = 500
    use_ema: bool = True
    ema_inv_gamma: float = 1.0
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    ema_min_decay: float = 0.0
    ema_update_after_step: int = 0

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"PolicyTrainConfig.lr must be > 0, got {self.lr}")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"PolicyTrainConfig.betas must be two values in [0, 1), got {self.betas}")
        if self.lr_warmup_steps < 0:
            raise ValueError(f"PolicyTrainConfig.lr_warmup_steps must be >= 0, got {self.lr_warmup_steps}")
        if self.lr_scheduler not in LR_SCHEDULES:
            raise ValueError(f"PolicyTrainConfig.lr_scheduler must be one of {LR_SCHEDULES}, got {self.lr_scheduler!r}")
        if not 0.0 <= self.ema_min_decay <= self.ema_max_decay <= 1.0:
            raise ValueError("PolicyTrainConfig: need 0 <= ema_min_decay <= ema_max_decay <= 1")


#: Named architecture presets. ``paper``: DP3's U-Net widths (262 M parameters with cond_dim 256).
#: ``cpu``: sized so one 10-step DDIM chunk (batch 1) runs in <= 30 ms p50 on one CPU core
#: (``t3dp_core.bench.policy``; 2.3 M parameters). Measured with torch.set_num_threads(1) on the 2-core
#: Xeon dev VM (AVX-512, load ~0.7), p50 / p99: (32, 64, 128) 21.7 / 22.3 ms, (48, 96, 192) 28.5 / 29.3 ms
#: (no margin), (64, 128, 256) 37.3 / 38.9 ms, (128, 256, 512) ~134 ms; paper preset ~1.45 s. At batch 1 and horizon 16 the step is bound by weight
#: traffic and per-op overhead, not FLOPs; ~3 ms of each chunk is the point encoder (2 x 512 points).
PRESETS: dict[str, DP3Config] = {
    "paper": DP3Config(down_dims=(512, 1024, 2048)),
    # obs_stride 8 chosen on move_pill_bottle's dev split (session 10, docs/results.md): the oracle over three
    # training seeds 41.1 -> 57.8 %, +16.7 [+1.1, +31.1] points paired per specification; the paper preset keeps DP3's 1.
    "cpu": DP3Config(down_dims=(32, 64, 128), obs_stride=8),
}


def make_config(preset: str, **overrides: Any) -> DP3Config:
    """The named preset with ``overrides`` applied, e.g. ``make_config("cpu", cond_dim=0)``."""
    if preset not in PRESETS:
        raise KeyError(f"unknown DP3 preset {preset!r}; known: {sorted(PRESETS)}")
    return dataclasses.replace(PRESETS[preset], **overrides)


def build_noise_scheduler(cfg: DP3Config) -> DDIMScheduler:
    """DDIM as DP3 configures it: squaredcos_cap_v2 betas, clipped samples, alpha_T=1, no step offset
    (:class:`t3dp_core.models.ddim.DDIMScheduler`, the numbers of diffusers' DDIMScheduler with this config)."""
    return DDIMScheduler(
        num_train_timesteps=cfg.num_train_timesteps,
        beta_schedule=cfg.beta_schedule,
        clip_sample=cfg.clip_sample,
        prediction_type=cfg.prediction_type,
        set_alpha_to_one=True,
        steps_offset=0,
    )


class DP3PointEncoder(nn.Module):
    """DP3's PointNet-style encoder ("DP3 encoder"): per-point MLP, max-pool, projection.

    Per point: Linear(3, 64) -> LN -> ReLU -> Linear(64, 128) -> LN -> ReLU -> Linear(128, 256) -> LN -> ReLU
    (as in DP3's ``PointNetEncoderXYZ`` with ``use_layernorm``); max over points; Linear(256, out_dim) -> LN.

    Input (B, N, 3) xyz [m] (not normalised); output (B, out_dim). Invariant to the order of the N points.
    """

    def __init__(self, *, in_channels: int = 3, out_dim: int = 64, hidden_dims: tuple[int, ...] = (64, 128, 256)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_channels
        for width in hidden_dims:
            layers += [nn.Linear(prev, width), nn.LayerNorm(width), nn.ReLU()]
            prev = width
        self.in_channels = in_channels
        self.out_dim = out_dim
        self.mlp = nn.Sequential(*layers)
        self.final_projection = nn.Sequential(nn.Linear(prev, out_dim), nn.LayerNorm(out_dim))
        #: Backward through each cloud's winning points only (:mod:`t3dp_core.models.pointpool`: the same values
        #: and gradients); False is the dense pass (``t3dp bench train``'s baseline).
        self.sparse_backward = True

    def forward(self, points: Tensor) -> Tensor:
        if points.ndim != 3 or points.shape[-1] != self.in_channels or points.shape[1] < 1:
            raise ValueError(
                f"DP3PointEncoder: points must have shape (B, N, {self.in_channels}) with N >= 1, got {tuple(points.shape)}"
            )
        pooled = max_pool_mlp(self.mlp, points, sparse_backward=self.sparse_backward)  # (B, 256)
        return self.final_projection(pooled)


class DP3ObsEncoder(nn.Module):
    """Encodes the observation steps into the U-Net's global condition (without the language part).

    point_cloud (B, T_obs, N, 3) [m], state (B, T_obs, state_dim) normalised -> (B, T_obs * (64 + 64)),
    each step as [point feature (64) ++ state feature (64)], steps in time order.
    State MLP: Linear(state_dim, 64) -> ReLU -> Linear(64, 64) (DP3's ``create_mlp``).
    """

    def __init__(self, *, state_dim: int = STATE_DIM, point_feat_dim: int = 64, state_feat_dim: int = 64,
                 point_channels: int = 3) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.point_encoder = DP3PointEncoder(in_channels=point_channels, out_dim=point_feat_dim)
        self.state_mlp = nn.Sequential(
            nn.Linear(state_dim, state_feat_dim), nn.ReLU(), nn.Linear(state_feat_dim, state_feat_dim)
        )
        self.out_dim_per_step = point_feat_dim + state_feat_dim

    def forward(self, point_cloud: Tensor, state: Tensor) -> Tensor:
        batch, steps = point_cloud.shape[:2]
        pc_feat = self.point_encoder(point_cloud.reshape(batch * steps, *point_cloud.shape[2:]))
        st_feat = self.state_mlp(state.reshape(batch * steps, self.state_dim))
        return torch.cat([pc_feat, st_feat], dim=-1).reshape(batch, steps * self.out_dim_per_step)


class DP3Policy(nn.Module):
    """Language-conditioned DP3: observation encoder + ConditionalUnet1D + DDIM.

    All tensors are float, on the policy's device. Shapes (B = batch):

    * ``point_cloud`` (B, T_obs, num_points, 3) xyz [m], NOT normalised;
    * ``state`` (B, T_obs, state_dim), normalised to [-1, 1];
    * ``action`` (B, horizon, action_dim), normalised to [-1, 1];
    * ``cond`` (B, cond_dim) pooled language embedding; None / absent when ``cond_dim == 0``.

    ``T_obs`` must be >= ``n_obs_steps``; as in DP3 only the first ``n_obs_steps`` steps are used (so a
    dataset may hand over horizon-long observation windows).
    """

    def __init__(self, cfg: DP3Config) -> None:
        super().__init__()
        self.cfg = cfg
        self.obs_encoder = DP3ObsEncoder(
            state_dim=cfg.state_dim, point_feat_dim=cfg.point_feat_dim, state_feat_dim=cfg.state_feat_dim,
            point_channels=cfg.point_channels,
        )
        self.model = ConditionalUnet1D(
            cfg.action_dim,
            global_cond_dim=cfg.global_cond_dim,
            diffusion_step_embed_dim=cfg.diffusion_step_embed_dim,
            down_dims=cfg.down_dims,
            kernel_size=cfg.kernel_size,
            n_groups=cfg.n_groups,
        )
        self.noise_scheduler = build_noise_scheduler(cfg)
        if cfg.cond_standardize and cfg.cond_dim > 0:
            self.register_buffer("cond_shift", torch.zeros(cfg.cond_dim))
            self.register_buffer("cond_gain", torch.ones(1))

    def fit_condition_scale(self, conditions: Tensor) -> None:
        """Set ``cond_shift`` / ``cond_gain`` (:attr:`DP3Config.cond_standardize`) from the (K, cond_dim) conditions
        of the K distinct training instructions. Raises ValueError when the policy does not standardise its
        condition, or the conditions are not K >= 2 distinct finite rows of cond_dim."""
        if not hasattr(self, "cond_shift"):
            raise ValueError("fit_condition_scale: this policy has cond_standardize=False (or cond_dim 0)")
        conditions = torch.as_tensor(conditions, dtype=torch.float32)
        if conditions.dim() != 2 or conditions.shape[1] != self.cfg.cond_dim or not torch.isfinite(conditions).all():
            raise ValueError(f"fit_condition_scale needs finite (K, {self.cfg.cond_dim}) conditions, got {tuple(conditions.shape)}")
        unique = torch.unique(conditions, dim=0)
        mean = unique.mean(0)
        spread = float((unique - mean).pow(2).mean().sqrt())
        if len(unique) < 2 or spread == 0.0:
            raise ValueError(f"fit_condition_scale needs >= 2 distinct conditions, got {len(unique)}")
        with torch.no_grad():
            self.cond_shift.copy_(mean.to(self.cond_shift))
            self.cond_gain.fill_(1.0 / spread)

    # ----------------------------------------------------------------------------------------- helpers
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype

    def _check_obs(self, point_cloud: Tensor, state: Tensor, cond: Tensor | None) -> tuple[Tensor, Tensor, Tensor | None]:
        cfg = self.cfg
        if not isinstance(point_cloud, Tensor) or point_cloud.ndim != 4 or point_cloud.shape[2:] != (cfg.num_points, cfg.point_channels):
            shape = tuple(point_cloud.shape) if isinstance(point_cloud, Tensor) else type(point_cloud).__name__
            raise ValueError(f"point_cloud must have shape (B, T_obs, {cfg.num_points}, {cfg.point_channels}) "
                             f"(point_frame {cfg.point_frame!r}: point_features), got {shape}")
        batch, steps = point_cloud.shape[:2]
        if steps < cfg.n_obs_steps:
            raise ValueError(f"point_cloud has {steps} observation steps, need at least n_obs_steps={cfg.n_obs_steps}")
        if not isinstance(state, Tensor) or state.ndim != 3 or state.shape[0] != batch or state.shape[2] != cfg.state_dim:
            shape = tuple(state.shape) if isinstance(state, Tensor) else type(state).__name__
            raise ValueError(f"state must have shape ({batch}, T_obs, {cfg.state_dim}), got {shape}")
        if state.shape[1] < cfg.n_obs_steps:
            raise ValueError(f"state has {state.shape[1]} observation steps, need at least n_obs_steps={cfg.n_obs_steps}")
        if cfg.cond_dim > 0:
            if cond is None:
                raise ValueError(f"cond of shape ({batch}, {cfg.cond_dim}) is required (cond_dim={cfg.cond_dim})")
            if not isinstance(cond, Tensor) or cond.shape != (batch, cfg.cond_dim):
                shape = tuple(cond.shape) if isinstance(cond, Tensor) else type(cond).__name__
                raise ValueError(f"cond must have shape ({batch}, {cfg.cond_dim}), got {shape}")
            cond = cond.to(self.dtype)
        elif cond is not None and cond.numel() > 0:
            raise ValueError(f"cond given with shape {tuple(cond.shape)} but the policy has cond_dim=0 (DP3 baseline)")
        else:
            cond = None
        to = cfg.n_obs_steps
        return point_cloud[:, :to].to(self.dtype), state[:, :to].to(self.dtype), cond

    def global_condition(self, point_cloud: Tensor, state: Tensor, cond: Tensor | None = None) -> Tensor:
        """U-Net global condition (B, global_cond_dim): encoded observation steps ++ language condition."""
        point_cloud, state, cond = self._check_obs(point_cloud, state, cond)
        feat = self.obs_encoder(point_cloud, state)
        if cond is not None:
            if hasattr(self, "cond_shift"):
                cond = (cond - self.cond_shift.to(cond.dtype)) * self.cond_gain.to(cond.dtype)
            feat = torch.cat([feat, cond], dim=-1)
        return feat

    # ---------------------------------------------------------------------------------------- training
    def compute_loss(self, batch: dict[str, Tensor | None]) -> Tensor:
        """Diffusion training loss (scalar) on a normalised batch.

        ``batch``: ``point_cloud`` (B, T_obs, num_points, 3) [m], ``state`` (B, T_obs, state_dim),
        ``action`` (B, horizon, action_dim), ``cond`` (B, cond_dim) or absent/None when cond_dim == 0.
        Draws noise and diffusion steps from torch's global RNG. Loss = MSE(network output, target), the
        target being the clean actions (prediction_type sample), the noise (epsilon) or the velocity.
        """
        for key in ("point_cloud", "state", "action"):
            if key not in batch or batch[key] is None:
                raise KeyError(f"compute_loss: batch is missing {key!r}")
        cfg = self.cfg
        action = batch["action"]
        global_cond = self.global_condition(batch["point_cloud"], batch["state"], batch.get("cond"))
        bsz = global_cond.shape[0]
        if action.shape != (bsz, cfg.horizon, cfg.action_dim):
            raise ValueError(f"action must have shape ({bsz}, {cfg.horizon}, {cfg.action_dim}), got {tuple(action.shape)}")
        action = action.to(self.dtype)

        noise = torch.randn(action.shape, device=action.device, dtype=action.dtype)
        timesteps = torch.randint(0, cfg.num_train_timesteps, (bsz,), device=action.device, dtype=torch.long)
        noisy = self.noise_scheduler.add_noise(action, noise, timesteps)
        pred = self.model(noisy, timesteps, global_cond)

        if cfg.prediction_type == "sample":
            target = action
        elif cfg.prediction_type == "epsilon":
            target = noise
        else:  # v_prediction
            target = self.noise_scheduler.get_velocity(action, noise, timesteps)
        return F.mse_loss(pred, target)

    # ---------------------------------------------------------------------------------------- sampling
    @torch.no_grad()
    def sample(
        self,
        point_cloud: Tensor,
        state: Tensor,
        cond: Tensor | None = None,
        generator: torch.Generator | None = None,
        *,
        denoiser: Callable[[Tensor, list[Tensor]], Tensor] | None = None,
        guide: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """Sample a normalised action sequence (B, horizon, action_dim) by ``num_inference_steps`` DDIM steps.

        The initial noise is drawn from ``generator`` (on the generator's device, then moved), so the same
        generator seed gives the same output; DDIM with eta 0 is otherwise deterministic. With clip_sample the
        result lies in [-1, 1]. Un-normalise with the dataset's action normaliser.

        ``denoiser(sample, film)`` runs one U-Net step instead of the eager model (e.g. a
        :class:`~t3dp_core.models.inference.TracedDenoiser` of ``self.model``; :func:`make_denoiser`).

        ``guide = (target, weight)``: a normalised sequence (B or 1, horizon, action_dim) and weights in [0, 1]
        per row (horizon,) or per row and action dimension (horizon, action_dim); every DDIM step pulls the
        clean-sample estimate toward ``target`` by ``weight``
        (:meth:`DDIMScheduler.step`), so rows of weight 1 come out as the target and the rest are denoised
        consistently with them (inpainting; the planner's ``consistency``). None: plain sampling.
        """
        cfg = self.cfg
        global_cond = self.global_condition(point_cloud, state, cond)
        bsz = global_cond.shape[0]
        shape = (bsz, cfg.horizon, cfg.action_dim)
        noise_device = generator.device if generator is not None else global_cond.device
        trajectory = torch.randn(shape, generator=generator, device=noise_device, dtype=global_cond.dtype)
        trajectory = trajectory.to(global_cond.device)

        target = weight = None
        if guide is not None:
            target = guide[0].to(device=global_cond.device, dtype=global_cond.dtype)
            weight = guide[1].to(device=global_cond.device, dtype=global_cond.dtype).reshape(1, cfg.horizon, -1)
            if target.shape[-2:] != shape[-2:]:
                raise ValueError(f"guide target must be (..., {cfg.horizon}, {cfg.action_dim}), got {tuple(target.shape)}")
        scheduler = self.noise_scheduler
        scheduler.set_timesteps(cfg.num_inference_steps, device=global_cond.device)
        # The condition is fixed over the loop: evaluate every block's FiLM for all steps at once.
        film = self.model.precompute_film(scheduler.timesteps, global_cond if cfg.global_cond_dim > 0 else None,
                                          batch=bsz)
        for i, t in enumerate(scheduler.timesteps):
            step_film = [f[i] for f in film]
            model_output = self.model(trajectory, t, film=step_film) if denoiser is None else denoiser(trajectory, step_film)
            # eta 0: no noise drawn
            trajectory = scheduler.step(model_output, t, trajectory, x0_target=target, x0_weight=weight).prev_sample
        return trajectory


# --------------------------------------------------------------------------------------- optimisation
def build_optimizer(policy: nn.Module, cfg: PolicyTrainConfig | None = None, *, fused: bool = True) -> torch.optim.AdamW:
    """AdamW over all trainable parameters (lr 1e-4, betas (0.95, 0.999), weight decay 1e-6 by default), fused: one
    kernel over every parameter instead of a loop of small ops (the same update to float rounding; 25 -> 4 ms a
    step for the ``cpu`` preset on one core here). A run resumed from a checkpoint of an unfused optimiser stays
    unfused (the saved parameter groups carry the flag); ``fused=False`` is the loop (``t3dp bench train``'s baseline)."""
    cfg = cfg or PolicyTrainConfig()
    params = [p for p in policy.parameters() if p.requires_grad]
    if not params:
        raise ValueError("build_optimizer: the policy has no trainable parameters")
    return torch.optim.AdamW(params, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps, weight_decay=cfg.weight_decay, fused=fused)


def lr_lambda(name: str, *, warmup_steps: int, total_steps: int) -> Callable[[int], float]:
    """The factor on the base learning rate after ``step`` optimiser steps, for ``LambdaLR``.

    Warm-up (all but ``constant``): step / max(1, warmup_steps) while step < warmup_steps. Then, with
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps):
    ``cosine``: max(0, (1 + cos(pi * progress)) / 2) (a half cosine from 1 to 0 at ``total_steps``);
    ``linear``: max(0, 1 - progress); ``constant_with_warmup`` and ``constant``: 1.
    """
    if name not in LR_SCHEDULES:
        raise ValueError(f"unknown learning-rate schedule {name!r}; known: {LR_SCHEDULES}")
    if name == "constant":
        warmup_steps = 0
    decay_steps = float(max(1, total_steps - warmup_steps))

    # A plain function (not a callable object): LambdaLR.state_dict then stores ``lr_lambdas: [None]``, as the
    # checkpoints written with diffusers' get_scheduler do.
    def factor(step: int) -> float:
        if step < warmup_steps:
            return float(step) / float(max(1, warmup_steps))
        if name == "cosine":
            return max(0.0, 0.5 * (1.0 + math.cos(math.pi * (float(step - warmup_steps) / decay_steps))))
        if name == "linear":
            return max(0.0, float(total_steps - step) / decay_steps)
        return 1.0

    return factor


def build_lr_scheduler(
    optimizer: torch.optim.Optimizer, cfg: PolicyTrainConfig | None = None, total_steps: int = 1
) -> torch.optim.lr_scheduler.LambdaLR:
    """``cfg.lr_scheduler`` (default cosine decay to 0 over ``total_steps`` optimiser steps after a linear warm-up of
    ``lr_warmup_steps``) as a ``LambdaLR`` with :func:`lr_lambda`: the same factors as diffusers' ``get_scheduler``.

    Call ``scheduler.step()`` once per optimiser step.
    """
    cfg = cfg or PolicyTrainConfig()
    if total_steps < 1:
        raise ValueError(f"build_lr_scheduler: total_steps must be >= 1, got {total_steps}")
    factor = lr_lambda(cfg.lr_scheduler, warmup_steps=cfg.lr_warmup_steps, total_steps=total_steps)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def build_ema(policy: nn.Module | Iterable[nn.Parameter], cfg: PolicyTrainConfig | None = None) -> EMA:
    """:class:`~t3dp_core.models.ema.EMA` with DP3's warm-up schedule: decay_k = 1 - (1 + j / inv_gamma) ** -power,
    j = k - 1 - update_after_step (0 for j <= 0), clipped to [ema_min_decay, ema_max_decay] (inv_gamma 1.0, power
    0.75, max 0.9999); the fused (``foreach``) update.

    Use ``ema.step(policy.parameters())`` after each optimiser step, ``ema.copy_to(eval_policy.parameters())``
    (or ``ema.store`` / ``copy_to`` / ``restore``) for evaluation, and ``ema.state_dict()`` for checkpoints.
    The policy has no buffers (LayerNorm / GroupNorm only), so parameters are its whole state.
    """
    cfg = cfg or PolicyTrainConfig()
    params = policy.parameters() if isinstance(policy, nn.Module) else policy
    return EMA(
        params,
        decay=cfg.ema_max_decay,
        min_decay=cfg.ema_min_decay,
        update_after_step=cfg.ema_update_after_step,
        use_ema_warmup=True,
        inv_gamma=cfg.ema_inv_gamma,
        power=cfg.ema_power,
        foreach=True,  # one fused update over all tensors instead of a Python loop per parameter
    )
