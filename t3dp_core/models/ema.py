"""Exponential moving average of a network's parameters, with DP3's warm-up decay (stage III).

Replaces ``diffusers.training_utils.EMAModel`` (whose import pulls in transformers and torch._dynamo, ~13 s on
the 2-core machine) with the same behaviour for what stage III uses; ``tests/test_ddim.py`` checks it against
diffusers 0.43, a dev-only dependency.

Decay at optimisation step k (k = 1 on the first :meth:`EMA.step`), with j = k - update_after_step - 1:

* j <= 0: decay 0 (the shadow becomes a copy of the online weights);
* warm-up (``use_ema_warmup``, DP3's choice): 1 - (1 + j / inv_gamma) ** -power;
  otherwise (1 + j) / (10 + j);
* then clipped to [min_decay, decay] (``decay`` is the maximum, 0.9999 in DP3).

Update: shadow <- shadow - (1 - decay) * (shadow - param) for parameters that require grad; frozen
parameters are copied. Only parameters are tracked, not buffers (the DP3 policy has none: LayerNorm and
GroupNorm only). ``foreach=True`` does each update as a few fused ``torch._foreach_*`` calls over all tensors
instead of a Python loop per parameter; the arithmetic (a subtraction, then a subtraction scaled by
``alpha``) is the one diffusers used, so shadows and resumed runs match the old ones to the bit.

Why ``torch._foreach_*`` and not ``torch.optim.swa_utils.AveragedModel``: AveragedModel deep-copies the module,
keeps its state as a module state_dict with an ``n_averaged`` buffer and averages with a fixed decay (lerp),
so the warm-up needs a custom averaging function anyway, the arithmetic would no longer match the diffusers
shadows bit for bit, and checkpoints would change layout. Stage III already owns the evaluation copy it
``copy_to``-s into, and its checkpoints store ``shadow_params`` (``ema.safetensors``) plus the scalar state
of :meth:`EMA.state_dict` (``trainer.json``), the keys diffusers wrote, so checkpoints made before this module
keep resuming.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor, nn

__all__ = ["EMA"]


class EMA:
    """Shadow copies of ``parameters`` averaged by :meth:`step` (see the module docstring for the decay).

    Public state (as in diffusers' ``EMAModel``): ``shadow_params``, ``decay`` (the maximum decay), ``min_decay``,
    ``update_after_step``, ``use_ema_warmup``, ``inv_gamma``, ``power``, ``optimization_step`` (steps taken),
    ``cur_decay_value`` (decay of the last step, None before the first) and ``foreach``.
    """

    def __init__(self, parameters: Iterable[nn.Parameter], *, decay: float = 0.9999, min_decay: float = 0.0, update_after_step: int = 0,
                 use_ema_warmup: bool = True, inv_gamma: float = 1.0, power: float = 0.75, foreach: bool = True) -> None:
        if isinstance(parameters, nn.Module):
            raise TypeError("EMA: pass module.parameters(), not the module")
        if not 0.0 <= min_decay <= decay <= 1.0:
            raise ValueError(f"EMA: need 0 <= min_decay <= decay <= 1, got min_decay={min_decay}, decay={decay}")
        self.shadow_params: list[Tensor] = [p.detach().clone() for p in parameters]
        self.temp_stored_params: list[Tensor] | None = None
        self.decay = decay
        self.min_decay = min_decay
        self.update_after_step = update_after_step
        self.use_ema_warmup = use_ema_warmup
        self.inv_gamma = inv_gamma
        self.power = power
        self.optimization_step = 0
        self.cur_decay_value: float | None = None
        self.foreach = foreach

    def _params(self, parameters: Iterable[nn.Parameter], what: str) -> list[Tensor]:
        params = list(parameters)
        if len(params) != len(self.shadow_params):
            raise ValueError(f"EMA.{what}: got {len(params)} parameters, the EMA tracks {len(self.shadow_params)}")
        return params

    def get_decay(self, optimization_step: int) -> float:
        """The decay used by the ``optimization_step``-th call of :meth:`step` (1-based)."""
        j = max(0, optimization_step - self.update_after_step - 1)
        if j <= 0:
            return 0.0
        if self.use_ema_warmup:
            value = 1 - (1 + j / self.inv_gamma) ** -self.power
        else:
            value = (1 + j) / (10 + j)
        return max(min(value, self.decay), self.min_decay)

    @torch.no_grad()
    def step(self, parameters: Iterable[nn.Parameter]) -> None:
        """Average the current ``parameters`` (same order as at construction) into the shadows."""
        params = self._params(parameters, "step")
        self.optimization_step += 1
        decay = self.get_decay(self.optimization_step)
        self.cur_decay_value = decay
        one_minus_decay = 1 - decay
        if self.foreach:
            trained = [(s, p) for s, p in zip(self.shadow_params, params) if p.requires_grad]
            frozen = [(s, p) for s, p in zip(self.shadow_params, params) if not p.requires_grad]
            if frozen:
                torch._foreach_copy_([s for s, _ in frozen], [p for _, p in frozen], non_blocking=True)
            if trained:
                shadows = [s for s, _ in trained]
                torch._foreach_sub_(shadows, torch._foreach_sub(shadows, [p for _, p in trained]), alpha=one_minus_decay)
        else:
            for s, p in zip(self.shadow_params, params):
                if p.requires_grad:
                    s.sub_(one_minus_decay * (s - p))
                else:
                    s.copy_(p)

    @torch.no_grad()
    def copy_to(self, parameters: Iterable[nn.Parameter]) -> None:
        """Write the averaged weights into ``parameters`` (e.g. an evaluation copy of the network)."""
        params = self._params(parameters, "copy_to")
        if self.foreach:
            torch._foreach_copy_([p.data for p in params], [s.to(p.device).data for s, p in zip(self.shadow_params, params)])
        else:
            for s, p in zip(self.shadow_params, params):
                p.data.copy_(s.to(p.device).data)

    def store(self, parameters: Iterable[nn.Parameter]) -> None:
        """Keep a CPU copy of ``parameters`` so that :meth:`restore` can put them back after a ``copy_to``."""
        self.temp_stored_params = [p.detach().cpu().clone() for p in parameters]

    @torch.no_grad()
    def restore(self, parameters: Iterable[nn.Parameter]) -> None:
        """Put back what :meth:`store` saved (and forget it)."""
        if self.temp_stored_params is None:
            raise RuntimeError("EMA.restore: nothing stored (call store first)")
        params = list(parameters)
        if len(params) != len(self.temp_stored_params):
            raise ValueError(f"EMA.restore: got {len(params)} parameters, {len(self.temp_stored_params)} were stored")
        for stored, p in zip(self.temp_stored_params, params):
            p.data.copy_(stored.to(p.device))
        self.temp_stored_params = None

    def to(self, device: str | torch.device | None = None, dtype: torch.dtype | None = None, non_blocking: bool = False) -> None:
        """Move the shadows (floating-point ones also cast to ``dtype``)."""
        self.shadow_params = [s.to(device=device, dtype=dtype, non_blocking=non_blocking) if s.is_floating_point()
                              else s.to(device=device, non_blocking=non_blocking) for s in self.shadow_params]

    def state_dict(self) -> dict:
        """The scalar state and ``shadow_params`` (references, not copies), with diffusers' keys."""
        return {
            "decay": self.decay,
            "min_decay": self.min_decay,
            "optimization_step": self.optimization_step,
            "update_after_step": self.update_after_step,
            "use_ema_warmup": self.use_ema_warmup,
            "inv_gamma": self.inv_gamma,
            "power": self.power,
            "shadow_params": self.shadow_params,
        }

    @torch.no_grad()
    def load_state_dict(self, state_dict: dict) -> None:
        """Restore :meth:`state_dict` (missing keys keep their current values; written by this class or by
        diffusers' ``EMAModel``). Shadows are copied into the existing tensors, so they keep their device and
        dtype; a count or shape mismatch is a ValueError."""
        checks = {"decay": (float, int), "min_decay": (float, int), "optimization_step": int, "update_after_step": int,
                  "use_ema_warmup": bool, "inv_gamma": (float, int), "power": (float, int)}
        values = {k: state_dict.get(k, getattr(self, k)) for k in checks}
        for key, types in checks.items():
            bad_bool = isinstance(values[key], bool) and types is not bool
            if not isinstance(values[key], types) or bad_bool:
                raise ValueError(f"EMA.load_state_dict: invalid {key} {values[key]!r}")
        if not 0.0 <= values["min_decay"] <= values["decay"] <= 1.0:
            raise ValueError(f"EMA.load_state_dict: need 0 <= min_decay <= decay <= 1, got {values['min_decay']}, {values['decay']}")
        shadows = state_dict.get("shadow_params")
        if shadows is not None:
            shadows = list(shadows)
            if len(shadows) != len(self.shadow_params) or not all(isinstance(s, Tensor) for s in shadows):
                raise ValueError(f"EMA.load_state_dict: expected {len(self.shadow_params)} shadow tensors, got {len(shadows)}")
            for i, (own, new) in enumerate(zip(self.shadow_params, shadows)):
                if own.shape != new.shape:
                    raise ValueError(f"EMA.load_state_dict: shadow {i} has shape {tuple(new.shape)}, expected {tuple(own.shape)}")
            for own, new in zip(self.shadow_params, shadows):
                own.copy_(new)
        for key, value in values.items():
            setattr(self, key, value)
