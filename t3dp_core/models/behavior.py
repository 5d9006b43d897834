"""Stage I of T3DP: the behaviour encoder ``e_phi`` and the reward decoder ``d_psi``.

Paper: Section "Behavior Representation Learning from Demonstrations" and Appendix "Behavior Encoder".

A length-``L`` window ``{(s_t, a_t, r_t)}`` of one demonstration is tokenised per timestep into three tokens,

* state token ``s~_t``  = Linear(PointNet(point cloud) ++ MLP(proprioceptive state)),
* action token ``a~_t`` = MLP(action),
* reward token ``r~_t`` = MLP(scalar reward),

arranged in temporal order ``[s~_1, a~_1, r~_1, s~_2, a~_2, r~_2, ...]`` (``3L`` tokens). The three tokens of one
timestep share ONE learned temporal position embedding (indexed by the timestep), and each token also gets a
learned modality ("type") embedding (0 = state, 1 = action, 2 = reward) so the Transformer can tell the three
tokens of a timestep apart. A bidirectional (unmasked) pre-LayerNorm ``nn.TransformerEncoder`` processes the
sequence, a linear layer projects every token to ``out_dim`` and the behaviour embedding is the masked mean over
the valid token outputs. Stage II uses the pooled embedding (global alignment) and the state and action hidden
states ``[h^s_1, h^a_1, ..., h^s_T, h^a_T]`` (fine-grained alignment; reward tokens excluded).

The reward decoder predicts the reward of a query transition ``(s, a)`` from the same episode but outside the
encoded window, from the behaviour embedding; encoder and decoder are trained jointly with an MSE loss.

Input conventions (for the encoder, the decoder and :class:`BehaviorModel`):

* point clouds: xyz in metres in the robot base frame, ``num_points`` points per cloud, not normalised here;
* proprioceptive states, actions and rewards: ALREADY NORMALISED by the caller (e.g. per-dimension
  standardisation fitted on the training set); this module applies no normalisation of its own;
* state / action order and units before normalisation: :mod:`t3dp_core.robot` (6 joints [rad] + gripper [m]).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from t3dp_core.models.pointpool import max_pool_mlp
from t3dp_core.robot import ACTION_DIM, STATE_DIM

__all__ = [
    "BehaviorEncoderConfig",
    "RewardDecoderConfig",
    "BehaviorOutput",
    "PointNetEncoder",
    "StateTokenizer",
    "BehaviorEncoder",
    "RewardDecoder",
    "BehaviorModel",
    "encode_trajectory",
    "NUM_TOKEN_TYPES",
    "STATE_TOKEN",
    "ACTION_TOKEN",
    "REWARD_TOKEN",
]

#: Modality ("type") indices of the three tokens of one timestep, in their order within the timestep.
STATE_TOKEN = 0
ACTION_TOKEN = 1
REWARD_TOKEN = 2
NUM_TOKEN_TYPES = 3


def _check_positive(name: str, value: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


def _check_dims(name: str, dims: tuple[int, ...]) -> None:
    if len(dims) == 0:
        raise ValueError(f"{name} must not be empty")
    for d in dims:
        _check_positive(name, d)


@dataclass
class BehaviorEncoderConfig:
    """Hyper-parameters of :class:`BehaviorEncoder` (paper values are the defaults).

    Attributes:
        num_points: points per point cloud (every cloud must have exactly this many).
        state_dim: proprioceptive state size (7 for the PiPer: 6 joints + gripper).
        action_dim: action size (7 for the PiPer).
        d_model: Transformer hidden width (paper: 256); also the width of every token.
        out_dim: width of the output projection, i.e. of the behaviour embedding and hidden states (paper: 256).
        n_layers: Transformer encoder layers (paper: 2).
        n_heads: attention heads (paper: 4).
        dropout: dropout in the Transformer and on the input tokens (paper: 0.1).
        ff_dim: feed-forward width inside each Transformer layer; we use the standard 4 * d_model = 1024
            (the paper does not state it).
        max_timesteps: size of the learned temporal position table; windows/trajectories may have at most this
            many timesteps (full demonstrations are up to ~400 steps).
        pointnet_dims: output widths of the shared per-point MLP (Linear -> LayerNorm -> ReLU each); the last one
            is the PointNet feature size after max-pooling.
        state_hidden_dim: width of the two-layer proprioception MLP of the state token.
        token_hidden_dim: hidden width of the action and reward token MLPs.
        pointnet_chunk: default number of point clouds PointNet processes at once (0 = all at once). Under
            ``torch.no_grad`` this bounds the peak activation memory of encoding long trajectories.
    """

    num_points: int = 512
    state_dim: int = STATE_DIM
    action_dim: int = ACTION_DIM
    d_model: int = 256
    out_dim: int = 256
    n_layers: int = 2
    n_heads: int = 4
    dropout: float = 0.1
    ff_dim: int = 1024
    max_timesteps: int = 512
    pointnet_dims: tuple[int, ...] = (64, 128, 256)
    state_hidden_dim: int = 64
    token_hidden_dim: int = 256
    pointnet_chunk: int = 0

    def __post_init__(self) -> None:
        for name in ("num_points", "state_dim", "action_dim", "d_model", "out_dim", "n_layers", "n_heads",
                     "ff_dim", "max_timesteps", "state_hidden_dim", "token_hidden_dim"):
            _check_positive(name, getattr(self, name))
        self.pointnet_dims = tuple(self.pointnet_dims)
        _check_dims("pointnet_dims", self.pointnet_dims)
        if self.d_model % self.n_heads != 0:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if not isinstance(self.pointnet_chunk, int) or self.pointnet_chunk < 0:
            raise ValueError(f"pointnet_chunk must be an int >= 0, got {self.pointnet_chunk!r}")


@dataclass
class RewardDecoderConfig:
    """Hyper-parameters of :class:`RewardDecoder`.

    Attributes:
        num_points, state_dim, action_dim: as in :class:`BehaviorEncoderConfig` (must match the data).
        embed_dim: width of the behaviour embedding it conditions on (the encoder's ``out_dim``).
        pointnet_dims: per-point MLP widths of the decoder's OWN small PointNet for the query observation.
        state_hidden_dim: width of the decoder's proprioception MLP.
        obs_proj_dim: output width of the observation projection.
        act_proj_dim: output width of the (linear) action projection.
        hidden_dims: hidden widths of the reward MLP (paper: two hidden layers of 256).
    """

    num_points: int = 512
    state_dim: int = STATE_DIM
    action_dim: int = ACTION_DIM
    embed_dim: int = 256
    pointnet_dims: tuple[int, ...] = (64, 128, 256)
    state_hidden_dim: int = 64
    obs_proj_dim: int = 128
    act_proj_dim: int = 128
    hidden_dims: tuple[int, ...] = (256, 256)

    def __post_init__(self) -> None:
        for name in ("num_points", "state_dim", "action_dim", "embed_dim", "state_hidden_dim", "obs_proj_dim",
                     "act_proj_dim"):
            _check_positive(name, getattr(self, name))
        self.pointnet_dims = tuple(self.pointnet_dims)
        self.hidden_dims = tuple(self.hidden_dims)
        _check_dims("pointnet_dims", self.pointnet_dims)
        _check_dims("hidden_dims", self.hidden_dims)


@dataclass
class BehaviorOutput:
    """What :meth:`BehaviorEncoder.forward` returns.

    Attributes:
        embedding: (B, out_dim) behaviour embedding, the mean of ``hidden`` over the valid tokens.
        hidden: (B, 3L, out_dim) per-token outputs in order (s_1, a_1, r_1, s_2, ...); padded tokens are zero.
        token_mask: (B, 3L) bool, True for tokens of valid timesteps.
    """

    embedding: Tensor
    hidden: Tensor
    token_mask: Tensor

    @property
    def num_timesteps(self) -> int:
        """L, the number of (possibly padded) timesteps."""
        return self.hidden.shape[1] // NUM_TOKEN_TYPES

    @property
    def timestep_mask(self) -> Tensor:
        """(B, L) bool valid-timestep mask."""
        return self.token_mask[:, ::NUM_TOKEN_TYPES]

    @property
    def state_action_hidden(self) -> Tensor:
        """(B, 2L, out_dim) state and action hidden states (h^s_1, h^a_1, h^s_2, h^a_2, ...), reward tokens excluded.

        These are the local behaviour tokens ``Z(tau)`` of the fine-grained alignment in stage II.
        """
        b, n, d = self.hidden.shape
        per_step = self.hidden.reshape(b, n // NUM_TOKEN_TYPES, NUM_TOKEN_TYPES, d)
        return per_step[:, :, : REWARD_TOKEN].reshape(b, -1, d)

    @property
    def state_action_mask(self) -> Tensor:
        """(B, 2L) bool mask matching :attr:`state_action_hidden`."""
        return self.timestep_mask.repeat_interleave(2, dim=1)


class PointNetEncoder(nn.Module):
    """PointNet: a shared per-point MLP (Linear -> LayerNorm -> ReLU per layer) followed by max-pooling.

    Input (N, P, 3) xyz [m]; output (N, dims[-1]). ``chunk`` > 0 processes at most ``chunk`` clouds at a time
    (results are identical; under ``torch.no_grad`` peak memory drops accordingly). While it trains, the backward
    pass runs over each cloud's winning points only (:func:`t3dp_core.models.pointpool.max_pool_mlp`).
    """

    def __init__(self, dims: tuple[int, ...], *, in_dim: int = 3) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_dim
        for d in dims:
            layers += [nn.Linear(prev, d), nn.LayerNorm(d), nn.ReLU(inplace=True)]
            prev = d
        self.mlp = nn.Sequential(*layers)
        self.out_dim = prev
        #: False: backpropagate through every point (``t3dp bench train``'s baseline); the same gradients.
        self.sparse_backward = True

    def forward(self, points: Tensor, *, chunk: int = 0) -> Tensor:
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must have shape (N, P, 3), got {tuple(points.shape)}")
        n = points.shape[0]
        if chunk <= 0 or n <= chunk:
            return max_pool_mlp(self.mlp, points, sparse_backward=self.sparse_backward)
        return torch.cat([max_pool_mlp(self.mlp, points[i : i + chunk], sparse_backward=self.sparse_backward)
                          for i in range(0, n, chunk)], dim=0)


class StateTokenizer(nn.Module):
    """State token: Linear(PointNet(cloud) ++ MLP(proprioception)) -> (N, out_dim).

    Inputs: point cloud (N, P, 3) [m, base frame], normalised proprioceptive state (N, state_dim).
    """

    def __init__(self, *, pointnet_dims: tuple[int, ...], state_dim: int, state_hidden_dim: int, out_dim: int) -> None:
        super().__init__()
        self.pointnet = PointNetEncoder(pointnet_dims)
        self.state_mlp = nn.Sequential(
            nn.Linear(state_dim, state_hidden_dim),
            nn.LayerNorm(state_hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(state_hidden_dim, state_hidden_dim),
        )
        self.fuse = nn.Linear(self.pointnet.out_dim + state_hidden_dim, out_dim)
        self.out_dim = out_dim

    def forward(self, point_cloud: Tensor, state: Tensor, *, chunk: int = 0) -> Tensor:
        return self.fuse_features(self.pointnet(point_cloud, chunk=chunk), state)

    def fuse_features(self, cloud_feature: Tensor, state: Tensor) -> Tensor:
        """Combine precomputed PointNet features (N, F) with states (N, state_dim) -> (N, out_dim)."""
        return self.fuse(torch.cat([cloud_feature, self.state_mlp(state)], dim=-1))


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out_dim))


def _check_shape(name: str, t: Any, expected: tuple[int | None, ...], spec: str) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {spec}, got {type(t).__name__}")
    ok = t.ndim == len(expected) and all(e is None or s == e for s, e in zip(t.shape, expected))
    if not ok:
        raise ValueError(f"{name} must have shape {spec}, got {tuple(t.shape)}")


class BehaviorEncoder(nn.Module):
    """Behaviour encoder ``e_phi``: window of (point cloud, state, action, reward) -> :class:`BehaviorOutput`.

    See the module docstring for the token layout. Memory: the PointNet over ``L * num_points`` points dominates;
    it runs only on valid timesteps and in chunks of ``point_chunk`` clouds (use with ``torch.no_grad`` and
    :func:`encode_trajectory` for long trajectories).
    """

    def __init__(self, config: BehaviorEncoderConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else BehaviorEncoderConfig()
        self.state_tokenizer = StateTokenizer(
            pointnet_dims=cfg.pointnet_dims,
            state_dim=cfg.state_dim,
            state_hidden_dim=cfg.state_hidden_dim,
            out_dim=cfg.d_model,
        )
        self.action_tokenizer = _mlp(cfg.action_dim, cfg.token_hidden_dim, cfg.d_model)
        self.reward_tokenizer = _mlp(1, cfg.token_hidden_dim, cfg.d_model)
        #: Learned temporal position table, one row per timestep, shared by the 3 tokens of that timestep.
        self.timestep_embedding = nn.Embedding(cfg.max_timesteps, cfg.d_model)
        #: Learned modality embedding: row STATE_TOKEN / ACTION_TOKEN / REWARD_TOKEN.
        self.type_embedding = nn.Embedding(NUM_TOKEN_TYPES, cfg.d_model)
        nn.init.normal_(self.timestep_embedding.weight, std=0.02)
        nn.init.normal_(self.type_embedding.weight, std=0.02)
        self.input_dropout = nn.Dropout(cfg.dropout)
        layer = nn.TransformerEncoderLayer(
            d_model=cfg.d_model,
            nhead=cfg.n_heads,
            dim_feedforward=cfg.ff_dim,
            dropout=cfg.dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.transformer = nn.TransformerEncoder(
            layer, num_layers=cfg.n_layers, norm=nn.LayerNorm(cfg.d_model), enable_nested_tensor=False
        )
        self.output_projection = nn.Linear(cfg.d_model, cfg.out_dim)

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def token_timesteps(num_timesteps: int, *, device: torch.device | str | None = None) -> Tensor:
        """(3L,) long: the temporal position index of every token, [0, 0, 0, 1, 1, 1, ..., L-1, L-1, L-1]."""
        return torch.arange(num_timesteps, device=device).repeat_interleave(NUM_TOKEN_TYPES)

    @staticmethod
    def token_types(num_timesteps: int, *, device: torch.device | str | None = None) -> Tensor:
        """(3L,) long: the modality of every token, [0, 1, 2, 0, 1, 2, ...] (state, action, reward)."""
        return torch.arange(NUM_TOKEN_TYPES, device=device).repeat(num_timesteps)

    def _validate(
        self, point_cloud: Tensor, state: Tensor, action: Tensor, reward: Tensor, mask: Tensor | None
    ) -> tuple[int, int]:
        cfg = self.config
        _check_shape("point_cloud", point_cloud, (None, None, cfg.num_points, 3), f"(B, L, {cfg.num_points}, 3)")
        b, l = point_cloud.shape[:2]
        if l == 0:
            raise ValueError("point_cloud has L = 0 timesteps; at least one is needed")
        _check_shape("state", state, (b, l, cfg.state_dim), f"(B={b}, L={l}, {cfg.state_dim})")
        _check_shape("action", action, (b, l, cfg.action_dim), f"(B={b}, L={l}, {cfg.action_dim})")
        _check_shape("reward", reward, (b, l), f"(B={b}, L={l})")
        if l > cfg.max_timesteps:
            raise ValueError(f"L = {l} timesteps exceeds max_timesteps = {cfg.max_timesteps}")
        if mask is not None:
            _check_shape("mask", mask, (b, l), f"(B={b}, L={l})")
            if mask.dtype != torch.bool:
                raise TypeError(f"mask must be a bool tensor, got dtype {mask.dtype}")
            if not bool(mask.any(dim=1).all()):
                raise ValueError("mask: every sequence needs at least one valid timestep")
        return b, l

    def tokenize(
        self,
        point_cloud: Tensor,
        state: Tensor,
        action: Tensor,
        reward: Tensor,
        mask: Tensor | None = None,
        *,
        point_chunk: int | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Build the input token sequence (before input dropout and the Transformer).

        Args: as :meth:`forward`.
        Returns:
            tokens: (B, 3L, d_model) = tokenizer output + timestep embedding + type embedding, in order
                (s_1, a_1, r_1, s_2, ...); tokens of padded timesteps are zero.
            token_mask: (B, 3L) bool, True for valid tokens.
        """
        b, l = self._validate(point_cloud, state, action, reward, mask)
        cfg = self.config
        chunk = cfg.pointnet_chunk if point_chunk is None else int(point_chunk)
        dev = point_cloud.device
        step_mask = torch.ones(b, l, dtype=torch.bool, device=dev) if mask is None else mask
        # Padded timesteps may hold garbage (even NaN): zero their inputs so nothing non-finite enters a layer
        # (also keeps gradients finite), and skip the PointNet on them.
        valid = step_mask.unsqueeze(-1)
        state = torch.where(valid, state, torch.zeros((), dtype=state.dtype, device=dev))
        action = torch.where(valid, action, torch.zeros((), dtype=action.dtype, device=dev))
        reward = torch.where(step_mask, reward, torch.zeros((), dtype=reward.dtype, device=dev))

        flat_clouds = point_cloud.reshape(b * l, cfg.num_points, 3)
        if mask is None:
            cloud_feat = self.state_tokenizer.pointnet(flat_clouds, chunk=chunk)
        else:
            idx = step_mask.reshape(-1).nonzero(as_tuple=True)[0]
            feat_valid = self.state_tokenizer.pointnet(flat_clouds.index_select(0, idx), chunk=chunk)
            cloud_feat = feat_valid.new_zeros(b * l, feat_valid.shape[-1]).index_copy(0, idx, feat_valid)
        s_tok = self.state_tokenizer.fuse_features(cloud_feat, state.reshape(b * l, -1)).reshape(b, l, -1)
        a_tok = self.action_tokenizer(action)
        r_tok = self.reward_tokenizer(reward.unsqueeze(-1))
        tokens = torch.stack([s_tok, a_tok, r_tok], dim=2)  # (B, L, 3, D): index 2 follows STATE/ACTION/REWARD
        tokens = tokens + self.timestep_embedding(torch.arange(l, device=dev))[None, :, None, :]
        tokens = tokens + self.type_embedding.weight[None, None, :, :]
        tokens = torch.where(valid.unsqueeze(-1), tokens, torch.zeros((), dtype=tokens.dtype, device=dev))
        token_mask = step_mask.repeat_interleave(NUM_TOKEN_TYPES, dim=1)
        return tokens.reshape(b, l * NUM_TOKEN_TYPES, -1), token_mask

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        point_cloud: Tensor,
        state: Tensor,
        action: Tensor,
        reward: Tensor,
        mask: Tensor | None = None,
        *,
        point_chunk: int | None = None,
    ) -> BehaviorOutput:
        """Encode a batch of windows.

        Args:
            point_cloud: (B, L, num_points, 3) xyz [m], robot base frame.
            state: (B, L, state_dim) normalised proprioceptive states.
            action: (B, L, action_dim) normalised actions.
            reward: (B, L) normalised rewards.
            mask: (B, L) bool, True for valid timesteps, or None (all valid). Padded timesteps may hold any
                values; they affect no valid output. Every row needs at least one valid timestep.
            point_chunk: clouds per PointNet chunk (None: ``config.pointnet_chunk``; 0: all at once).
        Returns:
            :class:`BehaviorOutput` with ``embedding`` (B, out_dim), ``hidden`` (B, 3L, out_dim) and
            ``token_mask`` (B, 3L).
        """
        tokens, token_mask = self.tokenize(point_cloud, state, action, reward, mask, point_chunk=point_chunk)
        x = self.input_dropout(tokens)
        padding = None if mask is None else ~token_mask
        x = self.transformer(x, src_key_padding_mask=padding)
        hidden = self.output_projection(x)
        keep = token_mask.unsqueeze(-1)
        hidden = torch.where(keep, hidden, torch.zeros((), dtype=hidden.dtype, device=hidden.device))
        counts = token_mask.sum(dim=1, keepdim=True).to(hidden.dtype)
        embedding = hidden.sum(dim=1) / counts
        return BehaviorOutput(embedding=embedding, hidden=hidden, token_mask=token_mask)


class RewardDecoder(nn.Module):
    """Reward decoder ``d_psi``: (behaviour embedding, query observation, query action) -> predicted reward.

    Observation projection: the decoder's own small PointNet + proprioception MLP (a :class:`StateTokenizer`)
    followed by a linear projection; action projection: linear. We do not share the encoder's state tokenizer so
    the decoder stays self-contained and the joint model has no tied tensors (safetensors refuses those); the
    extra PointNet runs on one cloud per sample, which is cheap. Then
    MLP(embedding ++ obs_proj ++ act_proj) -> hidden_dims (ReLU) -> 1.
    """

    def __init__(self, config: RewardDecoderConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else RewardDecoderConfig()
        self.obs_encoder = StateTokenizer(
            pointnet_dims=cfg.pointnet_dims,
            state_dim=cfg.state_dim,
            state_hidden_dim=cfg.state_hidden_dim,
            out_dim=cfg.obs_proj_dim,
        )
        self.obs_projection = nn.Linear(cfg.obs_proj_dim, cfg.obs_proj_dim)
        self.action_projection = nn.Linear(cfg.action_dim, cfg.act_proj_dim)
        layers: list[nn.Module] = []
        prev = cfg.embed_dim + cfg.obs_proj_dim + cfg.act_proj_dim
        for h in cfg.hidden_dims:
            layers += [nn.Linear(prev, h), nn.ReLU(inplace=True)]
            prev = h
        layers.append(nn.Linear(prev, 1))
        self.mlp = nn.Sequential(*layers)

    def forward(self, embedding: Tensor, point_cloud: Tensor, state: Tensor, action: Tensor) -> Tensor:
        """Predict the (normalised) reward of query transitions.

        Args:
            embedding: (B, embed_dim) behaviour embeddings.
            point_cloud: (B, num_points, 3) query observation xyz [m], base frame.
            state: (B, state_dim) normalised query proprioceptive state.
            action: (B, action_dim) normalised query action.
        Returns:
            (B,) predicted rewards.
        """
        cfg = self.config
        _check_shape("embedding", embedding, (None, cfg.embed_dim), f"(B, {cfg.embed_dim})")
        b = embedding.shape[0]
        _check_shape("point_cloud", point_cloud, (b, cfg.num_points, 3), f"(B={b}, {cfg.num_points}, 3)")
        _check_shape("state", state, (b, cfg.state_dim), f"(B={b}, {cfg.state_dim})")
        _check_shape("action", action, (b, cfg.action_dim), f"(B={b}, {cfg.action_dim})")
        obs = self.obs_projection(torch.relu(self.obs_encoder(point_cloud, state)))
        act = self.action_projection(action)
        return self.mlp(torch.cat([embedding, obs, act], dim=-1)).squeeze(-1)


_BATCH_KEYS = (
    "window_point_cloud",
    "window_state",
    "window_action",
    "window_reward",
    "query_point_cloud",
    "query_state",
    "query_action",
)


class BehaviorModel(nn.Module):
    """Stage I model: :class:`BehaviorEncoder` + :class:`RewardDecoder`, trained jointly by reward prediction.

    ``batch`` (a mapping of tensors; states / actions / rewards already normalised by the caller, point clouds xyz
    in metres in the base frame):

    * ``window_point_cloud`` (B, L, num_points, 3), ``window_state`` (B, L, state_dim),
      ``window_action`` (B, L, action_dim), ``window_reward`` (B, L), optional ``window_mask`` (B, L) bool;
    * ``query_point_cloud`` (B, num_points, 3), ``query_state`` (B, state_dim), ``query_action`` (B, action_dim),
      ``query_reward`` (B,) — a transition of the same episode outside the window (only for :meth:`loss`).
    """

    def __init__(
        self,
        encoder_config: BehaviorEncoderConfig | None = None,
        decoder_config: RewardDecoderConfig | None = None,
    ) -> None:
        super().__init__()
        enc_cfg = encoder_config if encoder_config is not None else BehaviorEncoderConfig()
        if decoder_config is None:
            decoder_config = RewardDecoderConfig(
                num_points=enc_cfg.num_points,
                state_dim=enc_cfg.state_dim,
                action_dim=enc_cfg.action_dim,
                embed_dim=enc_cfg.out_dim,
            )
        for name, enc_v, dec_v in (
            ("num_points", enc_cfg.num_points, decoder_config.num_points),
            ("state_dim", enc_cfg.state_dim, decoder_config.state_dim),
            ("action_dim", enc_cfg.action_dim, decoder_config.action_dim),
            ("out_dim/embed_dim", enc_cfg.out_dim, decoder_config.embed_dim),
        ):
            if enc_v != dec_v:
                raise ValueError(f"encoder and decoder configs disagree on {name}: {enc_v} != {dec_v}")
        self.encoder = BehaviorEncoder(enc_cfg)
        self.decoder = RewardDecoder(decoder_config)

    @staticmethod
    def _get(batch: Mapping[str, Tensor], key: str) -> Tensor:
        if key not in batch:
            raise KeyError(f"batch is missing {key!r}")
        return batch[key]

    def predict(self, batch: Mapping[str, Tensor], *, point_chunk: int | None = None) -> Tensor:
        """(B,) predicted query rewards for ``batch`` (see the class docstring)."""
        for key in _BATCH_KEYS:
            self._get(batch, key)
        out = self.encoder(
            batch["window_point_cloud"],
            batch["window_state"],
            batch["window_action"],
            batch["window_reward"],
            batch.get("window_mask"),
            point_chunk=point_chunk,
        )
        return self.decoder(out.embedding, batch["query_point_cloud"], batch["query_state"], batch["query_action"])

    def loss(self, batch: Mapping[str, Tensor], *, point_chunk: int | None = None) -> Tensor:
        """Scalar MSE between predicted and true ``query_reward`` (B,)."""
        target = self._get(batch, "query_reward")
        pred = self.predict(batch, point_chunk=point_chunk)
        _check_shape("query_reward", target, (pred.shape[0],), f"(B={pred.shape[0]},)")
        return nn.functional.mse_loss(pred, target.to(pred.dtype))

    def forward(self, batch: Mapping[str, Tensor], *, point_chunk: int | None = None) -> Tensor:
        """Same as :meth:`loss`."""
        return self.loss(batch, point_chunk=point_chunk)


def encode_trajectory(
    encoder: BehaviorEncoder,
    point_cloud: Tensor | np.ndarray,
    state: Tensor | np.ndarray,
    action: Tensor | np.ndarray,
    reward: Tensor | np.ndarray,
    *,
    chunk: int = 64,
) -> BehaviorOutput:
    """Encode one full trajectory without gradients, in eval mode (dropout off), e.g. to precompute stage II's
    frozen behaviour features.

    Args:
        encoder: the (trained) behaviour encoder; its train/eval mode is restored afterwards.
        point_cloud: (T, num_points, 3) xyz [m], base frame.
        state: (T, state_dim), action: (T, action_dim), reward: (T,) — normalised.
        chunk: clouds per PointNet chunk (bounds peak memory; 0 = all at once).
    Returns:
        :class:`BehaviorOutput` with batch size 1 (``embedding`` (1, out_dim), ``hidden`` (1, 3T, out_dim),
        ``state_action_hidden`` (1, 2T, out_dim)), on the encoder's device.
    """
    param = next(encoder.parameters())
    dev, dtype = param.device, param.dtype

    def prep(name: str, x: Tensor | np.ndarray) -> Tensor:
        if not isinstance(x, (Tensor, np.ndarray)):
            raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(x).__name__}")
        return torch.as_tensor(x).to(device=dev, dtype=dtype).unsqueeze(0)

    pc, st, ac, rw = (prep(n, x) for n, x in
                      (("point_cloud", point_cloud), ("state", state), ("action", action), ("reward", reward)))
    was_training = encoder.training
    encoder.eval()
    try:
        with torch.no_grad():
            return encoder(pc, st, ac, rw, None, point_chunk=chunk)
    finally:
        encoder.train(was_training)
