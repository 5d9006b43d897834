"""The DDIM noise scheduler of stage III: forward noising for training, deterministic (eta = 0) sampling.

Written here instead of importing ``diffusers.DDIMScheduler`` because importing diffusers costs 7-13 s per
process (it pulls in torch._dynamo and, for the EMA, transformers), which every process that trains, evaluates
or serves a policy paid. The maths is the same as diffusers 0.43's ``DDIMScheduler`` for the subset the policy
uses (``tests/test_ddim.py`` checks the numbers against it, which stays installed as a dev-only oracle):

* betas: ``squaredcos_cap_v2`` (the cosine schedule of Nichol & Dhariwal, each beta capped at 0.999),
  ``linear`` or ``scaled_linear`` between ``beta_start`` and ``beta_end``; float32.
  ``alphas_cumprod[t] = prod_{s <= t} (1 - beta_s)`` (float32 cumulative product).
* ``add_noise(x0, eps, t) = sqrt(abar_t) * x0 + sqrt(1 - abar_t) * eps`` in the samples' dtype.
* ``set_timesteps(n)``: "leading" spacing, ``t_i = (n - 1 - i) * (T // n) + steps_offset``
  (T = 100, n = 10: 90, 80, ..., 0).
* ``step(out, t, x_t)``: from the network output the clean sample ``x0`` and the noise ``eps`` are
  recovered according to ``prediction_type`` (``sample``: out is x0; ``epsilon``: out is eps; ``v_prediction``:
  out is v = sqrt(abar) eps - sqrt(1 - abar) x0); ``x0`` is clipped to [-clip_sample_range, clip_sample_range]
  when ``clip_sample`` (``eps`` keeps the unclipped value, as diffusers' default
  ``use_clipped_model_output=False``); then ``x_prev = sqrt(abar_prev) x0 + sqrt(1 - abar_prev) eps`` with
  ``abar_prev = alphas_cumprod[t - T // n]``, or ``final_alpha_cumprod`` (1 with ``set_alpha_to_one``, else
  ``alphas_cumprod[0]``) past the first step. No noise is added (eta = 0), so sampling is deterministic given
  the initial noise.

Not implemented (the policy never used them): eta > 0, dynamic thresholding, zero-terminal-SNR rescaling,
"linspace"/"trailing" timestep spacing, trained betas.

The per-step coefficients are taken as 0-d float32 tensors on the CPU and combined with the samples by the same
operations, in the same order, as diffusers, so results match it to the bit on the same device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["BETA_SCHEDULES", "PREDICTION_TYPES", "DDIMConfig", "DDIMScheduler", "DDIMStepOutput", "cosine_betas"]

BETA_SCHEDULES = ("squaredcos_cap_v2", "linear", "scaled_linear")
PREDICTION_TYPES = ("sample", "epsilon", "v_prediction")


@dataclass(frozen=True)
class DDIMConfig:
    """The scheduler's settings (field names as in diffusers' scheduler config, for readers who know it).

    Defaults are DP3's (100 training steps, cosine betas, clipped x0 predictions, alpha_T = 1, no offset,
    sample prediction), not diffusers' (1000 steps, linear betas, epsilon prediction).
    """

    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    set_alpha_to_one: bool = True
    steps_offset: int = 0
    prediction_type: str = "sample"

    def __post_init__(self) -> None:
        if self.num_train_timesteps < 1:
            raise ValueError(f"DDIMConfig.num_train_timesteps must be >= 1, got {self.num_train_timesteps}")
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"DDIMConfig.beta_schedule must be one of {BETA_SCHEDULES}, got {self.beta_schedule!r}")
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"DDIMConfig.prediction_type must be one of {PREDICTION_TYPES}, got {self.prediction_type!r}")
        if self.clip_sample_range <= 0:
            raise ValueError(f"DDIMConfig.clip_sample_range must be > 0, got {self.clip_sample_range}")
        if self.steps_offset < 0:
            raise ValueError(f"DDIMConfig.steps_offset must be >= 0, got {self.steps_offset}")


class DDIMStepOutput(NamedTuple):
    """One reverse step: ``prev_sample`` is x_{t-k} (the next loop input), ``pred_original_sample`` the (clipped) x0."""

    prev_sample: Tensor
    pred_original_sample: Tensor


def cosine_betas(num_steps: int, max_beta: float = 0.999) -> Tensor:
    """``squaredcos_cap_v2``: beta_i = min(1 - abar((i + 1) / T) / abar(i / T), max_beta) with
    abar(s) = cos((s + 0.008) / 1.008 * pi / 2) ** 2, computed in double precision, returned as float32."""

    def alpha_bar(s: float) -> float:
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta) for i in range(num_steps)]
    return torch.tensor(betas, dtype=torch.float32)


class DDIMScheduler:
    """DDIM with the configuration of :class:`DDIMConfig` (keyword arguments are its fields).

    Attributes: ``config``; ``betas``, ``alphas``, ``alphas_cumprod`` (T,) float32 on the CPU;
    ``final_alpha_cumprod`` (0-d); ``timesteps`` (int64, descending: all T training steps until
    :meth:`set_timesteps`, then the sampling steps, on the device given there); ``num_inference_steps``.
    """

    order = 1
    init_noise_sigma = 1.0

    def __init__(self, config: DDIMConfig | None = None, **kwargs) -> None:
        if config is not None and kwargs:
            raise TypeError("DDIMScheduler: pass either a DDIMConfig or its fields as keywords, not both")
        self.config = config if config is not None else DDIMConfig(**kwargs)
        cfg = self.config
        steps = cfg.num_train_timesteps
        if cfg.beta_schedule == "squaredcos_cap_v2":
            betas = cosine_betas(steps)
        elif cfg.beta_schedule == "linear":
            betas = torch.linspace(cfg.beta_start, cfg.beta_end, steps, dtype=torch.float32)
        else:  # scaled_linear
            betas = torch.linspace(cfg.beta_start**0.5, cfg.beta_end**0.5, steps, dtype=torch.float32) ** 2
        self.betas = betas
        self.alphas = 1.0 - betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)
        self.final_alpha_cumprod = torch.tensor(1.0) if cfg.set_alpha_to_one else self.alphas_cumprod[0]
        self.num_inference_steps: int | None = None
        self.timesteps = torch.arange(steps - 1, -1, -1, dtype=torch.int64)
        self._cumprod_cache: dict[tuple[torch.device, torch.dtype], Tensor] = {}

    def __len__(self) -> int:
        return self.config.num_train_timesteps

    def __repr__(self) -> str:
        return f"DDIMScheduler({self.config})"

    # ------------------------------------------------------------------------------------------ training
    def _cumprod_like(self, x: Tensor) -> Tensor:
        """alphas_cumprod on x's device, cast to x's dtype (cached; the cast happens before indexing, as in diffusers)."""
        key = (x.device, x.dtype)
        if key not in self._cumprod_cache:
            self._cumprod_cache[key] = self.alphas_cumprod.to(device=x.device).to(dtype=x.dtype)
        return self._cumprod_cache[key]

    def _coefficients(self, x: Tensor, timesteps: Tensor) -> tuple[Tensor, Tensor]:
        """sqrt(abar_t) and sqrt(1 - abar_t) per batch element, shaped (B, 1, ..., 1) to broadcast over x."""
        abar = self._cumprod_like(x)[timesteps.to(x.device)].flatten()
        shape = (-1,) + (1,) * (x.ndim - 1)
        return (abar**0.5).reshape(shape), ((1 - abar) ** 0.5).reshape(shape)

    def add_noise(self, original_samples: Tensor, noise: Tensor, timesteps: Tensor) -> Tensor:
        """Forward diffusion: sqrt(abar_t) x0 + sqrt(1 - abar_t) noise, ``timesteps`` (B,) int."""
        sqrt_abar, sqrt_one_minus = self._coefficients(original_samples, timesteps)
        return sqrt_abar * original_samples + sqrt_one_minus * noise

    def get_velocity(self, sample: Tensor, noise: Tensor, timesteps: Tensor) -> Tensor:
        """The v-prediction target sqrt(abar_t) noise - sqrt(1 - abar_t) x0."""
        sqrt_abar, sqrt_one_minus = self._coefficients(sample, timesteps)
        return sqrt_abar * noise - sqrt_one_minus * sample

    # ------------------------------------------------------------------------------------------ sampling
    def set_timesteps(self, num_inference_steps: int, device: str | torch.device | None = None) -> None:
        """Choose ``num_inference_steps`` sampling steps ("leading" spacing, see the module docstring)."""
        steps = self.config.num_train_timesteps
        if not 1 <= num_inference_steps <= steps:
            raise ValueError(f"num_inference_steps must be in 1..{steps} (num_train_timesteps), got {num_inference_steps}")
        self.num_inference_steps = num_inference_steps
        ratio = steps // num_inference_steps
        timesteps = torch.arange(num_inference_steps - 1, -1, -1, dtype=torch.int64) * ratio + self.config.steps_offset
        self.timesteps = timesteps.to(device)

    def step(self, model_output: Tensor, timestep: int | Tensor, sample: Tensor, *,
             x0_target: Tensor | None = None, x0_weight: Tensor | None = None) -> DDIMStepOutput:
        """One deterministic DDIM step from ``sample`` = x_t to x_{t - T // n}; see the module docstring.

        Guidance by replacement (inpainting): with ``x0_target`` (shaped like ``sample``) and ``x0_weight``
        (broadcastable to it, in [0, 1]) the clean-sample estimate is pulled toward the target,
        ``x0 <- x0 + w (target - x0)``, before the step, and the noise is re-derived from the guided ``x0`` (as
        if the network had predicted it), so that the last step returns the guided ``x0`` itself: rows of
        weight 1 come out equal to the target and the network denoises the others consistently with them."""
        if self.num_inference_steps is None:
            raise RuntimeError("DDIMScheduler.step: call set_timesteps first")
        cfg = self.config
        t = int(timestep)
        prev_t = t - cfg.num_train_timesteps // self.num_inference_steps
        abar_t = self.alphas_cumprod[t]
        abar_prev = self.alphas_cumprod[prev_t] if prev_t >= 0 else self.final_alpha_cumprod
        beta_t = 1 - abar_t
        if cfg.prediction_type == "sample":
            x0 = model_output
            eps = (sample - abar_t**0.5 * x0) / beta_t**0.5
        elif cfg.prediction_type == "epsilon":
            x0 = (sample - beta_t**0.5 * model_output) / abar_t**0.5
            eps = model_output
        else:  # v_prediction
            x0 = abar_t**0.5 * sample - beta_t**0.5 * model_output
            eps = abar_t**0.5 * model_output + beta_t**0.5 * sample
        if cfg.clip_sample:
            x0 = x0.clamp(-cfg.clip_sample_range, cfg.clip_sample_range)
        if x0_target is not None:
            if x0_weight is None:
                raise ValueError("DDIMScheduler.step: x0_target needs x0_weight")
            x0 = x0 + x0_weight * (x0_target - x0)
            eps = (sample - abar_t**0.5 * x0) / beta_t**0.5
        prev = abar_prev**0.5 * x0 + (1 - abar_prev) ** 0.5 * eps
        return DDIMStepOutput(prev_sample=prev, pred_original_sample=x0)
