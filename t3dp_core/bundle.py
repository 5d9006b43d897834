"""The deployable bundle: text side + policy + normaliser + a fingerprint, and the inference API.

    bundle = PolicyBundle.load("runs/pill/policy_fine/bundle")
    c = bundle.condition("Pick up the pill bottle and place it at x 31 cm, y -4 cm.")
    actions = bundle.predict([obs_prev, obs_now], c)      # (16, 7) joint targets [rad] + gripper [m]

    t3dp bundle info runs/pill/policy_fine/bundle

Folder layout: ``bundle.json`` (format, task, variant, fingerprint, DP3Config, control period),
``text.json`` / ``text.safetensors`` (the text side, :class:`TextConditioner`), ``policy.safetensors`` (EMA
weights), ``normalizer.safetensors`` (+ .json). Safetensors and JSON only.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
import torch
from safetensors.torch import save_file

from t3dp_core.checkpoint import CheckpointError, load_weights, read_json, read_safetensors
from t3dp_core.config import ConfigError, config_to_dict, load_config, unknown_keys
from t3dp_core.data.normalizer import MinMaxNormalizer
from t3dp_core.models.condition import TEXT_META, TextConditioner
from t3dp_core.models.dp3 import DP3Config, DP3Policy, point_features
from t3dp_core.models.backend import BACKENDS, DEFAULT_BACKEND, Backend
from t3dp_core.models.inference import make_denoiser
from t3dp_core.observation import Observation
from t3dp_core.robot import ACTION_DIM, STATE_DIM

BUNDLE_FORMAT = "t3dp-bundle"
BUNDLE_VERSION = 1


#: The keys of ``bundle.json`` (what :func:`write_bundle` writes); any other is refused by name.
BUNDLE_KEYS = ("format", "version", "task", "variant", "fingerprint", "cond_dim", "control_period_s", "policy", "extra")


def write_bundle(directory: str | os.PathLike, *, conditioner: TextConditioner, policy: DP3Policy, normalizer: MinMaxNormalizer,
                 task: str, control_period_s: float, extra: dict[str, Any] | None = None) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    conditioner.save(directory)
    save_file({k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}, str(directory / "policy.safetensors"))
    normalizer.save(directory / "normalizer.safetensors")
    meta = {
        "format": BUNDLE_FORMAT,
        "version": BUNDLE_VERSION,
        "task": task,
        "variant": conditioner.variant.name,
        "fingerprint": conditioner.fingerprint,
        "cond_dim": conditioner.cond_dim,
        "control_period_s": control_period_s,
        "policy": config_to_dict(policy.cfg),
        "extra": extra or {},
    }
    (directory / "bundle.json").write_text(json.dumps(meta, indent=2))
    return directory


def _check_text_side(directory: Path, cfg: DP3Config, meta: dict[str, Any], *, cond_dim: int | None, fingerprint: str | None) -> None:
    if cond_dim is not None and cond_dim != cfg.cond_dim:
        raise CheckpointError(f"{directory}: text side gives cond_dim {cond_dim} but the policy expects {cfg.cond_dim}")
    if fingerprint is not None and fingerprint != meta["fingerprint"]:
        raise CheckpointError(f"{directory}: text fingerprint {fingerprint} != bundle.json {meta['fingerprint']}")


def _load_text_side(directory: Path, cfg: DP3Config, meta: dict[str, Any]) -> TextConditioner:
    conditioner = TextConditioner.load(directory)
    _check_text_side(directory, cfg, meta, cond_dim=conditioner.cond_dim, fingerprint=conditioner.fingerprint)
    return conditioner


class InvalidChunkError(RuntimeError):
    """The policy produced a chunk of the wrong shape or with non-finite values (never executed)."""


class PolicyBundle:
    """A loaded bundle; ``predict`` is what the ROS policy node and the twin's evaluator call."""

    def __init__(self, *, meta: dict[str, Any], conditioner: TextConditioner | None, policy: DP3Policy, normalizer: MinMaxNormalizer,
                 path: Path, inference: Backend = DEFAULT_BACKEND) -> None:
        self.meta, self._conditioner, self.policy, self.normalizer, self.path = meta, conditioner, policy.eval(), normalizer, path
        self.inference = inference

    @property
    def conditioner(self) -> TextConditioner:
        """The text side (loaded and checked on first use for a bundle loaded with ``text="lazy"``)."""
        if self._conditioner is None:
            self._conditioner = _load_text_side(self.path, self.policy.cfg, self.meta)
        return self._conditioner

    @classmethod
    def load(cls, directory: str | os.PathLike, *, text: Literal["eager", "lazy"] = "eager",
             inference: Backend = DEFAULT_BACKEND) -> PolicyBundle:
        """Load and check a bundle folder (raises :class:`CheckpointError` naming the file and the problem).

        ``text="lazy"`` defers loading the text side (MiniLM through transformers: most of the load time) to the
        first :meth:`condition`; its ``text.json`` is still checked against the policy (cond_dim, fingerprint)
        here. The policy node uses it: it takes embeddings from the language node and never encodes text.
        ``inference``: how :meth:`predict` runs the denoiser (``onnx``, ``traced`` or ``eager``, see :attr:`inference`)."""
        if text not in ("eager", "lazy"):
            raise ValueError(f"text must be 'eager' or 'lazy', got {text!r}")
        directory = Path(directory)
        meta_path = directory / "bundle.json"
        if not meta_path.is_file():
            raise CheckpointError(f"not a bundle: {directory} has no bundle.json")
        meta = read_json(meta_path, what="bundle metadata")
        if meta.get("format") != BUNDLE_FORMAT:
            raise CheckpointError(f"{directory}: bundle.json format is {meta.get('format')!r}, expected {BUNDLE_FORMAT!r}")
        missing = [k for k in ("policy", "fingerprint", "control_period_s", "task", "variant") if k not in meta]
        if missing:
            raise CheckpointError(f"{meta_path}: lacks {', '.join(missing)} (written by an older or another tool?)")
        unknown = unknown_keys(meta, BUNDLE_KEYS)
        if unknown:
            raise CheckpointError(f"{meta_path}: {'; '.join(unknown)}")
        try:
            cfg = load_config(DP3Config, meta["policy"])
        except ConfigError as exc:
            raise CheckpointError(f"{meta_path}: policy: {exc}") from None
        policy = DP3Policy(cfg)
        load_weights(policy, read_safetensors(directory / "policy.safetensors"), where=str(directory / "policy.safetensors"))
        conditioner = None
        if text == "eager":
            conditioner = _load_text_side(directory, cfg, meta)
        elif (directory / TEXT_META).is_file():  # lazy: check what text.json declares now, the encoder on first use
            text_meta = read_json(directory / TEXT_META, what="text side metadata")
            _check_text_side(directory, cfg, meta, cond_dim=text_meta.get("cond_dim"), fingerprint=text_meta.get("fingerprint"))
        normalizer = MinMaxNormalizer.load(directory / "normalizer.safetensors")
        return cls(meta=meta, conditioner=conditioner, policy=policy, normalizer=normalizer, path=directory, inference=inference)

    @property
    def inference(self) -> Backend:
        """How :meth:`predict` runs the denoiser (:mod:`t3dp_core.models.inference`): ``onnx`` (the default:
        ONNX Runtime, ``eager``'s actions within float32 rounding, the fastest on a CPU), ``traced`` (a TorchScript
        trace, bit-identical to ``eager`` at the ``cpu`` preset's widths) or ``eager``. Settable; the export or
        trace is made on the next chunk (see :meth:`warm_up`)."""
        return self._inference

    @inference.setter
    def inference(self, backend: Backend) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"inference must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if getattr(self, "_inference", None) == backend:
            return  # keep the recorded trace
        self._inference: Backend = backend
        self._denoiser = make_denoiser(self.policy.model, backend)

    def warm_up(self) -> float:
        """Plan one chunk from an all-zero observation, so that one-off costs (the export of ``onnx`` inference:
        ~1 s at the ``cpu`` preset, ~30 s at ``paper``; the trace of ``traced``: ~1 / ~10 s) are paid now and not by the first real
        chunk. Returns its wall time [s]. The chunk is discarded, so an invalid one is not an error here: the
        planner refuses such chunks one by one where they would run."""
        cfg = self.config
        obs = Observation(points=np.zeros((cfg.num_points, 3), np.float32), state=np.zeros(STATE_DIM, np.float32))
        t0 = time.perf_counter()
        try:
            self.predict([obs], np.zeros(cfg.cond_dim, np.float32) if cfg.cond_dim > 0 else None, seed=0)
        except InvalidChunkError:
            pass
        return time.perf_counter() - t0

    @property
    def fingerprint(self) -> str:
        return self.meta["fingerprint"]

    @property
    def config(self) -> DP3Config:
        return self.policy.cfg

    @property
    def control_period_s(self) -> float:
        return float(self.meta["control_period_s"])

    def condition(self, instruction: str) -> np.ndarray:
        return self.conditioner.embed(instruction)

    @torch.inference_mode()
    def predict(self, obs_history: Sequence[Observation], condition: np.ndarray | None, *, seed: int | None = None,
                guide: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """(horizon, 7) actions in robot units from the last ``n_obs_steps`` observations (the oldest is
        repeated when fewer are given, as training pads episode starts) and a condition of ``cond_dim``.

        ``guide = (actions, weights)``: (horizon, 7) actions in robot units for the rows of the predicted
        sequence and weights in [0, 1], per row (horizon,) or per row and joint (horizon, 7) (entries of weight 0
        may hold NaN); the sampling is pulled toward them (:meth:`DP3Policy.sample`): the planner's consistency
        with the previous chunk."""
        cfg = self.config
        if not obs_history:
            raise ValueError("predict needs at least one observation")
        history = list(obs_history)[-cfg.n_obs_steps :]
        history = [history[0]] * (cfg.n_obs_steps - len(history)) + history
        points = np.stack([np.asarray(o.points, np.float32) for o in history])
        state = np.stack([np.asarray(o.state, np.float32) for o in history])
        if points.shape[1:] != (cfg.num_points, 3) or state.shape[1:] != (STATE_DIM,):
            raise ValueError(f"observation points must be ({cfg.num_points}, 3) and state ({STATE_DIM},), got {points.shape[1:]} and {state.shape[1:]}")
        if not (np.all(np.isfinite(points)) and np.all(np.isfinite(state))):
            raise ValueError("observation holds NaN or inf")
        cond = None
        if cfg.cond_dim > 0:
            c = np.asarray(condition, np.float32).reshape(-1) if condition is not None else np.zeros(0)
            if c.size != cfg.cond_dim or not np.all(np.isfinite(c)):
                raise ValueError(f"condition must be {cfg.cond_dim} finite values, got {c.size}")
            cond = torch.from_numpy(c)[None]
        gen = torch.Generator().manual_seed(seed) if seed is not None else None
        guide_t = None
        if guide is not None:
            g_actions, g_weights = (np.asarray(a, np.float64) for a in guide)
            if g_weights.ndim == 1 and g_weights.shape == (cfg.horizon,):
                g_weights = np.repeat(g_weights[:, None], ACTION_DIM, axis=1)
            if g_actions.shape != (cfg.horizon, ACTION_DIM) or g_weights.shape != (cfg.horizon, ACTION_DIM):
                raise ValueError(f"guide must be ({cfg.horizon}, {ACTION_DIM}) actions and ({cfg.horizon},) or "
                                 f"({cfg.horizon}, {ACTION_DIM}) weights, got {g_actions.shape} and {g_weights.shape}")
            if not (np.all((g_weights >= 0) & (g_weights <= 1)) and np.all(np.isfinite(g_actions[g_weights > 0]))):
                raise ValueError("guide weights must lie in [0, 1] and the guided rows be finite")
            g_actions = np.where(g_weights > 0, g_actions, 0.0)
            target = self.normalizer.normalize("action", g_actions.astype(np.float32))
            guide_t = (torch.from_numpy(np.asarray(target, np.float32))[None], torch.from_numpy(g_weights.astype(np.float32)))
        points = point_features(points, state, cfg.point_frame)
        norm_state = torch.from_numpy(self.normalizer.normalize("state", state))[None]
        actions = self.policy.sample(torch.from_numpy(points)[None], norm_state, cond, generator=gen,
                                     denoiser=self._denoiser, guide=guide_t)[0].numpy()
        out = self.normalizer.unnormalize("action", actions).astype(np.float64)
        if out.shape != (cfg.horizon, ACTION_DIM) or not np.all(np.isfinite(out)):
            raise InvalidChunkError(f"policy produced an invalid chunk of shape {out.shape}")
        return out

    def info(self) -> dict[str, Any]:
        cfg = self.config
        return {
            "path": str(self.path),
            "task": self.meta["task"],
            "variant": self.meta["variant"],
            "fingerprint": self.fingerprint,
            "cond_dim": cfg.cond_dim,
            "text_encoder": (self.conditioner.encoder.name if self.conditioner.encoder is not None else None),
            "policy_params": sum(p.numel() for p in self.policy.parameters()),
            "inference": self.inference,
            "down_dims": list(cfg.down_dims),
            "horizon": cfg.horizon,
            "n_obs_steps": cfg.n_obs_steps,
            "n_action_steps": cfg.n_action_steps,
            "control_period_s": self.control_period_s,
            "size_mb": round(sum(f.stat().st_size for f in self.path.iterdir() if f.is_file()) / 2**20, 2),
            "extra": self.meta.get("extra", {}),
        }
