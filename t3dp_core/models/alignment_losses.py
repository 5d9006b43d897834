"""Stage II language-behaviour alignment losses (paper Sec. 4.3, Appendix "Text Encoder and Language-Behavior Alignment").

Pure torch, no model code. With B paired (trajectory, instruction) items in a batch:

* ``global_infonce``: bidirectional in-batch InfoNCE between the pooled behaviour embedding ``c_tau`` (B, D)
  and the pooled instruction embedding ``c_l`` (B, D), cosine logits divided by a learnable temperature gamma
  (initialised at 0.02, see :class:`LearnableTemperature`).
* ``late_interaction_scores``: fine-grained scores between the behaviour state/action hidden states Z (B, N, D)
  and the projected instruction tokens E (B, M, D), built from s_ij = cos(z_i, e_j) and the smooth maximum
  ``lme`` (LME_beta, beta = 1 / match temperature = 1 / 0.05 = 20).
* ``local_alignment_loss``: the same bidirectional contrastive construction over those scores (temperature 0.07).
* ``alignment_loss``: L_align = L_global + lambda * L_local with lambda = 0.25.
* ``outcome_targets``: soft targets for L_global from what the demonstrations did (the ``soft`` variant, not in the
  paper): item q is a positive of item b in proportion to exp(-|o_b - o_q|^2 / 2 sigma^2), o the demonstration's
  outcome (where its tool ended, [m]), so the instruction space inherits the distances between behaviours
  instead of one-hot separation.

Items that share a specification id (``spec_ids``) are duplicates, not negatives: off-diagonal logits between
them are removed from every softmax denominator, only the diagonal positive is kept.

Usage::

    >>> import torch
    >>> from t3dp_core.models.alignment_losses import AlignmentLoss, AlignmentLossConfig
    >>> loss_fn = AlignmentLoss(AlignmentLossConfig())
    >>> B, N, M, D = 4, 10, 7, 256
    >>> out = loss_fn(torch.randn(B, D), torch.randn(B, D, requires_grad=True),
    ...               torch.randn(B, N, D), torch.ones(B, N, dtype=torch.bool),
    ...               torch.randn(B, M, D), torch.ones(B, M, dtype=torch.bool),
    ...               spec_ids=torch.tensor([0, 0, 1, 2]))
    >>> out.total.backward()
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

__all__ = [
    "AlignmentLossConfig",
    "AlignmentLossOutput",
    "LearnableTemperature",
    "AlignmentLoss",
    "lme",
    "global_infonce",
    "late_interaction_scores",
    "local_alignment_loss",
    "alignment_loss",
    "outcome_targets",
]

_DEFAULT_MIN_TEMPERATURE = 0.005
_DEFAULT_MAX_TEMPERATURE = 1.0
# Largest number of (b, q, i, j) similarity entries materialised at once in late_interaction_scores (64 MiB fp32).
_DEFAULT_CHUNK_ELEMENTS = 1 << 24


@dataclass
class AlignmentLossConfig:
    """Hyper-parameters of the stage II alignment objective (paper appendix values as defaults).

    ``match_temperature`` is the LME sharpness as a temperature: beta = 1 / match_temperature.
    ``min_temperature`` / ``max_temperature`` bound the learnable global temperature when it is read.
    ``chunk_elements`` bounds the size of the similarity block materialised by the late interaction.
    """

    init_temperature: float = 0.02
    match_temperature: float = 0.05
    local_temperature: float = 0.07
    local_weight: float = 0.25
    min_temperature: float = _DEFAULT_MIN_TEMPERATURE
    max_temperature: float = _DEFAULT_MAX_TEMPERATURE
    learnable_temperature: bool = True
    chunk_elements: int = _DEFAULT_CHUNK_ELEMENTS
    #: ``soft`` variant: width sigma of the outcome kernel of :func:`outcome_targets` [m].
    outcome_sigma_m: float = 0.03

    def __post_init__(self) -> None:
        for name in ("init_temperature", "match_temperature", "local_temperature", "min_temperature", "outcome_sigma_m"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"AlignmentLossConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.min_temperature <= self.init_temperature <= self.max_temperature:
            raise ValueError(
                "AlignmentLossConfig: need min_temperature <= init_temperature <= max_temperature, got "
                f"{self.min_temperature} <= {self.init_temperature} <= {self.max_temperature}"
            )
        if self.local_weight < 0.0:
            raise ValueError(f"AlignmentLossConfig.local_weight must be >= 0, got {self.local_weight}")
        if self.chunk_elements < 1:
            raise ValueError(f"AlignmentLossConfig.chunk_elements must be >= 1, got {self.chunk_elements}")

    @property
    def beta(self) -> float:
        """LME sharpness beta = 1 / match_temperature (20 for the paper's 0.05)."""
        return 1.0 / self.match_temperature


@dataclass
class AlignmentLossOutput:
    """Scalar tensors: ``total = global_loss + local_weight * local_loss``; ``temperature`` is the gamma used."""

    total: Tensor
    global_loss: Tensor
    local_loss: Tensor
    temperature: Tensor

    def as_dict(self) -> dict[str, Tensor]:
        return {
            "total": self.total,
            "global": self.global_loss,
            "local": self.local_loss,
            "temperature": self.temperature,
        }


class LearnableTemperature(nn.Module):
    """Learnable contrastive temperature gamma stored as ``log_temperature`` = log(gamma).

    Reading :attr:`temperature` returns exp(log_temperature) clamped to [min_temperature, max_temperature]
    (inside the range the gradient flows to ``log_temperature``; outside it is zero).
    """

    def __init__(
        self,
        init: float = 0.02,
        *,
        min_temperature: float = _DEFAULT_MIN_TEMPERATURE,
        max_temperature: float = _DEFAULT_MAX_TEMPERATURE,
        learnable: bool = True,
    ) -> None:
        super().__init__()
        if not 0.0 < min_temperature <= max_temperature:
            raise ValueError(f"need 0 < min_temperature <= max_temperature, got {min_temperature}, {max_temperature}")
        if not min_temperature <= init <= max_temperature:
            raise ValueError(f"initial temperature {init} outside [{min_temperature}, {max_temperature}]")
        self.min_temperature = float(min_temperature)
        self.max_temperature = float(max_temperature)
        self.log_temperature = nn.Parameter(torch.tensor(math.log(init), dtype=torch.float32), requires_grad=learnable)

    @property
    def temperature(self) -> Tensor:
        """Clamped gamma, a 0-d tensor."""
        return self.log_temperature.exp().clamp(self.min_temperature, self.max_temperature)

    def forward(self) -> Tensor:
        return self.temperature

    def extra_repr(self) -> str:
        return f"temperature={float(self.temperature):.4g}, range=[{self.min_temperature}, {self.max_temperature}]"


# ----------------------------------------------------------------------------------------------------------------
# LME


def _lme_unchecked(x: Tensor, beta: float, dim: int, mask: Tensor | None) -> Tensor:
    """LME_beta along ``dim``; slices with no valid entry give 0. ``mask`` broadcasts against ``x``.

    Computed as m + log1p(mean(expm1(beta (x - m)))) / beta with m the (masked) maximum, which equals
    (logsumexp(beta x) - log K) / beta but stays accurate in float32 for both very large beta (-> max) and very
    small beta (-> mean), where the plain form loses all digits to the cancellation against log K.
    """
    if mask is None:
        m = x.detach().amax(dim=dim, keepdim=True)
        y = torch.expm1(beta * (x - m)).mean(dim=dim, keepdim=True)
        return (m + torch.log1p(y) / beta).squeeze(dim)
    mask = mask.expand_as(x)
    neg_inf = torch.finfo(x.dtype).min
    m = torch.where(mask, x.detach(), neg_inf).amax(dim=dim, keepdim=True)
    count = mask.sum(dim=dim, keepdim=True)
    empty = count == 0
    m = torch.where(empty, torch.zeros_like(m), m)
    shifted = torch.where(mask, x - m, torch.zeros_like(x))  # masked entries: expm1(0) = 0, no inf * 0
    y = torch.expm1(beta * shifted).sum(dim=dim, keepdim=True) / count.clamp_min(1).to(x.dtype)
    out = m + torch.log1p(y) / beta
    return torch.where(empty, torch.zeros_like(out), out).squeeze(dim)


def lme(x: Tensor, beta: float, dim: int = -1, *, mask: Tensor | None = None) -> Tensor:
    """Log-mean-exp smooth maximum LME_beta(x) = (1/beta) log((1/K) sum_k exp(beta x_k)) along ``dim``.

    Args:
        x: any float tensor.
        beta: sharpness > 0; beta -> inf gives the max, beta -> 0 the mean.
        dim: reduced dimension (removed from the output).
        mask: bool tensor broadcastable to ``x``; False entries are excluded from the sum and from the count K.

    Returns:
        ``x`` reduced over ``dim``.

    Raises:
        ValueError: beta <= 0, or a slice along ``dim`` has no valid entry.
    """
    if not beta > 0.0:
        raise ValueError(f"lme: beta must be > 0, got {beta}")
    if mask is not None:
        if mask.dtype != torch.bool:
            raise TypeError(f"lme: mask must be a bool tensor, got {mask.dtype}")
        try:
            full = mask.expand_as(x)
        except RuntimeError as exc:
            raise ValueError(f"lme: mask of shape {tuple(mask.shape)} does not broadcast to {tuple(x.shape)}") from exc
        if not bool(full.any(dim=dim).all()):
            raise ValueError("lme: a slice along dim has no valid (unmasked) entry")
    return _lme_unchecked(x, float(beta), dim, mask)


# ----------------------------------------------------------------------------------------------------------------
# helpers


def _resolve_temperature(
    temperature: Tensor | float | LearnableTemperature, *, is_log: bool, min_t: float, max_t: float
) -> Tensor:
    if isinstance(temperature, LearnableTemperature):
        return temperature.temperature
    t = torch.as_tensor(temperature, dtype=torch.float32)
    if t.numel() != 1:
        raise ValueError(f"temperature must be a scalar, got shape {tuple(t.shape)}")
    t = t.reshape(())
    if is_log:
        t = t.exp()
    elif not bool(t > 0):
        raise ValueError(f"temperature must be > 0, got {float(t)}")
    return t.clamp(min_t, max_t)


def _duplicate_mask(spec_ids: Tensor | None, batch: int, device: torch.device) -> Tensor | None:
    """(B, B) bool: True where q != b share a specification id (removed from the denominators)."""
    if spec_ids is None:
        return None
    if spec_ids.shape != (batch,):
        raise ValueError(f"spec_ids must have shape ({batch},), got {tuple(spec_ids.shape)}")
    if spec_ids.dtype.is_floating_point or spec_ids.dtype == torch.bool or spec_ids.is_complex():
        raise TypeError(f"spec_ids must be an integer tensor, got {spec_ids.dtype}")
    spec_ids = spec_ids.to(device)
    same = spec_ids[:, None] == spec_ids[None, :]
    return same & ~torch.eye(batch, dtype=torch.bool, device=device)


def _bidirectional_ce(logits_rows: Tensor, logits_cols: Tensor, dup: Tensor | None) -> Tensor:
    """-(1/2B) sum_b [log softmax_q(rows[b, q])[b] + log softmax_q(cols[q, b])[b]] with duplicates removed."""
    if dup is not None:
        fill = torch.finfo(logits_rows.dtype).min
        logits_rows = logits_rows.masked_fill(dup, fill)
        logits_cols = logits_cols.masked_fill(dup, fill)
    target = torch.arange(logits_rows.shape[0], device=logits_rows.device)
    return 0.5 * (F.cross_entropy(logits_rows, target) + F.cross_entropy(logits_cols.t(), target))


def _soft_bidirectional_ce(logits: Tensor, targets: Tensor) -> Tensor:
    """-(1/2B) sum_b sum_q P[b, q] [log softmax_q(logits[b, :])[q] + log softmax_q(logits[:, b])[q]], P symmetric."""
    return 0.5 * (-(targets * F.log_softmax(logits, dim=1)).sum(1).mean() - (targets * F.log_softmax(logits.t(), dim=1)).sum(1).mean())


def outcome_targets(outcomes: Tensor, sigma: float) -> Tensor:
    """(B, B) soft targets: row b is softmax_q(-|o_b - o_q|^2 / (2 sigma^2)) over the batch.

    Args:
        outcomes: (B, K) what each demonstration did (the ``soft`` variant: its tool's final position [m], in
            ``base_link``); items with the same outcome share their weight, so duplicates of a specification
            are positives of each other instead of being removed.
        sigma: kernel width, in the unit of ``outcomes`` (> 0).

    Returns:
        symmetric-kernel, row-normalised float tensor (each row sums to 1; the diagonal is the largest entry).
    """
    _check_batch("outcomes", outcomes, 2)
    if not sigma > 0.0:
        raise ValueError(f"outcome_targets: sigma must be > 0, got {sigma}")
    if not bool(torch.isfinite(outcomes).all()):
        raise ValueError("outcome_targets: outcomes contain non-finite values")
    d2 = torch.cdist(outcomes, outcomes).square()
    return torch.softmax(-d2 / (2.0 * sigma * sigma), dim=1)


def _check_batch(name: str, x: Tensor, ndim: int) -> None:
    if x.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dims, got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a float tensor, got {x.dtype}")


# ----------------------------------------------------------------------------------------------------------------
# global


def global_infonce(
    c_tau: Tensor,
    c_l: Tensor,
    log_temperature: Tensor | float | LearnableTemperature,
    spec_ids: Tensor | None = None,
    *,
    min_temperature: float = _DEFAULT_MIN_TEMPERATURE,
    max_temperature: float = _DEFAULT_MAX_TEMPERATURE,
    targets: Tensor | None = None,
) -> Tensor:
    """Bidirectional in-batch InfoNCE over L2-normalised pooled embeddings (paper's L_global).

    logits[b, q] = cos(c_tau_b, c_l_q) / gamma;
    L = -(1/2B) sum_b [log softmax_q(logits[b, :])[b] + log softmax_q(logits[:, b])[b]].

    Args:
        c_tau: (B, D) pooled behaviour embeddings.
        c_l: (B, D) pooled instruction embeddings.
        log_temperature: log(gamma) as a 0-d tensor / float, or a :class:`LearnableTemperature`;
            gamma is clamped to [min_temperature, max_temperature].
        spec_ids: optional (B,) integer specification ids; q != b with the same id are not negatives.
        targets: optional (B, B) soft targets (:func:`outcome_targets`) replacing the one-hot diagonal; then
            ``spec_ids`` is not used (duplicates carry their share of the target).

    Returns:
        0-d loss tensor.
    """
    _check_batch("c_tau", c_tau, 2)
    _check_batch("c_l", c_l, 2)
    if c_tau.shape != c_l.shape:
        raise ValueError(f"c_tau {tuple(c_tau.shape)} and c_l {tuple(c_l.shape)} must have the same shape")
    gamma = _resolve_temperature(log_temperature, is_log=True, min_t=min_temperature, max_t=max_temperature)
    gamma = gamma.to(device=c_tau.device, dtype=c_tau.dtype)
    logits = F.normalize(c_tau, dim=-1, eps=1e-8) @ F.normalize(c_l, dim=-1, eps=1e-8).t() / gamma
    if targets is not None:
        if targets.shape != logits.shape:
            raise ValueError(f"targets must have shape {tuple(logits.shape)}, got {tuple(targets.shape)}")
        return _soft_bidirectional_ce(logits, targets.to(device=logits.device, dtype=logits.dtype))
    return _bidirectional_ce(logits, logits, _duplicate_mask(spec_ids, c_tau.shape[0], c_tau.device))


# ----------------------------------------------------------------------------------------------------------------
# late interaction


def _late_interaction_block(
    z: Tensor, z_mask: Tensor, e: Tensor, e_mask: Tensor, beta: float
) -> tuple[Tensor, Tensor]:
    """Scores for a block of trajectories z (b, N, D) against all instructions e (Q, M, D); inputs unit-norm."""
    s = torch.einsum("bnd,qmd->bqnm", z, e)  # (b, Q, N, M)
    zm = z_mask[:, None, :, None]  # (b, 1, N, 1)
    em = e_mask[None, :, None, :]  # (1, Q, 1, M)
    # tau -> l: for each segment i, LME over the instruction tokens j; mean over valid segments.
    per_i = _lme_unchecked(s, beta, -1, em)  # (b, Q, N)
    zf = z_mask[:, None, :].to(s.dtype)
    t2l = (per_i * zf).sum(-1) / zf.sum(-1)
    # l -> tau: for each token j, LME over the segments i; mean over valid tokens.
    per_j = _lme_unchecked(s, beta, -2, zm)  # (b, Q, M)
    ef = e_mask[None, :, :].to(s.dtype)
    l2t = (per_j * ef).sum(-1) / ef.sum(-1)
    return t2l, l2t


def late_interaction_scores(
    Z: Tensor,
    z_mask: Tensor | None,
    E: Tensor,
    e_mask: Tensor | None,
    beta: float = 20.0,
    *,
    chunk_elements: int = _DEFAULT_CHUNK_ELEMENTS,
    use_checkpoint: bool | None = None,
) -> tuple[Tensor, Tensor]:
    """Directional late-interaction scores between every trajectory b and every instruction q.

    With s_ij = cos(z_i, e_j) between the hidden states of Z_b and the tokens of E_q:

    * ``S_tau_to_l[b, q]`` = mean over valid i of LME_beta over valid j of s_ij,
    * ``S_l_to_tau[b, q]`` = mean over valid j of LME_beta over valid i of s_ij.

    Args:
        Z: (B, N, D) behaviour state/action hidden states.
        z_mask: (B, N) bool, True for valid states (None: all valid).
        E: (B, M, D) projected instruction tokens.
        e_mask: (B, M) bool, True for valid tokens (None: all valid).
        beta: LME sharpness (1 / match temperature).
        chunk_elements: at most this many (b, q, i, j) similarities are materialised at once; trajectories are
            processed in chunks of max(1, chunk_elements // (B N M)).
        use_checkpoint: recompute each chunk in backward instead of storing its intermediates
            (default: when grad is enabled and there is more than one chunk), keeping memory at one chunk.

    Returns:
        ``(S_tau_to_l, S_l_to_tau)``, both (B, B), rows indexed by trajectory b and columns by instruction q.
    """
    _check_batch("Z", Z, 3)
    _check_batch("E", E, 3)
    B, N, D = Z.shape
    if E.shape[0] != B or E.shape[2] != D:
        raise ValueError(f"Z {tuple(Z.shape)} and E {tuple(E.shape)} must agree on batch size and feature dim")
    M = E.shape[1]
    if not beta > 0.0:
        raise ValueError(f"beta must be > 0, got {beta}")
    z_mask = _check_mask("z_mask", z_mask, (B, N), Z.device)
    e_mask = _check_mask("e_mask", e_mask, (B, M), E.device)
    z = F.normalize(Z, dim=-1, eps=1e-8)
    e = F.normalize(E, dim=-1, eps=1e-8)
    chunk = max(1, int(chunk_elements) // max(1, B * N * M))
    if use_checkpoint is None:
        use_checkpoint = torch.is_grad_enabled() and chunk < B and (z.requires_grad or e.requires_grad)
    t2l_parts: list[Tensor] = []
    l2t_parts: list[Tensor] = []
    for start in range(0, B, chunk):
        sl = slice(start, min(B, start + chunk))
        if use_checkpoint:
            t2l, l2t = checkpoint(
                _late_interaction_block, z[sl], z_mask[sl], e, e_mask, float(beta), use_reentrant=False
            )
        else:
            t2l, l2t = _late_interaction_block(z[sl], z_mask[sl], e, e_mask, float(beta))
        t2l_parts.append(t2l)
        l2t_parts.append(l2t)
    return torch.cat(t2l_parts, 0), torch.cat(l2t_parts, 0)


def _check_mask(name: str, mask: Tensor | None, shape: tuple[int, int], device: torch.device) -> Tensor:
    if mask is None:
        return torch.ones(shape, dtype=torch.bool, device=device)
    if mask.dtype != torch.bool:
        raise TypeError(f"{name} must be a bool tensor, got {mask.dtype}")
    if tuple(mask.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(mask.shape)}")
    empty = (~mask.any(dim=1)).nonzero().flatten().tolist()
    if empty:
        raise ValueError(f"{name}: batch items {empty} have no valid entry")
    return mask.to(device)


def local_alignment_loss(
    Z: Tensor,
    z_mask: Tensor | None,
    E: Tensor,
    e_mask: Tensor | None,
    *,
    beta: float = 20.0,
    temperature: Tensor | float = 0.07,
    spec_ids: Tensor | None = None,
    chunk_elements: int = _DEFAULT_CHUNK_ELEMENTS,
) -> Tensor:
    """Bidirectional contrastive loss over the late-interaction scores (paper's L_local).

    L = -(1/2B) sum_b [log softmax_q(S_tau_to_l[b, :] / T)[b] + log softmax_q(S_l_to_tau[:, b] / T)[b]]:
    trajectory b against all instructions q for tau -> l, instruction b against all trajectories q for l -> tau.

    Args:
        Z, z_mask, E, e_mask, beta: as in :func:`late_interaction_scores`.
        temperature: local contrastive temperature T (> 0, not clamped).
        spec_ids: optional (B,) integer specification ids; same-spec items are not negatives.

    Returns:
        0-d loss tensor.
    """
    t2l, l2t = late_interaction_scores(Z, z_mask, E, e_mask, beta, chunk_elements=chunk_elements)
    t = torch.as_tensor(temperature, dtype=t2l.dtype, device=t2l.device)
    if t.numel() != 1 or not bool(t > 0):
        raise ValueError(f"local temperature must be a positive scalar, got {temperature}")
    t = t.reshape(())
    return _bidirectional_ce(t2l / t, l2t / t, _duplicate_mask(spec_ids, Z.shape[0], Z.device))


def alignment_loss(
    c_tau: Tensor,
    c_l: Tensor,
    Z: Tensor,
    z_mask: Tensor | None,
    E: Tensor,
    e_mask: Tensor | None,
    log_temperature: Tensor | float | LearnableTemperature,
    *,
    spec_ids: Tensor | None = None,
    beta: float = 20.0,
    local_temperature: Tensor | float = 0.07,
    local_weight: float = 0.25,
    min_temperature: float = _DEFAULT_MIN_TEMPERATURE,
    max_temperature: float = _DEFAULT_MAX_TEMPERATURE,
    chunk_elements: int = _DEFAULT_CHUNK_ELEMENTS,
    targets: Tensor | None = None,
) -> AlignmentLossOutput:
    """L_align = L_global + local_weight * L_local (shapes as in :func:`global_infonce` and
    :func:`late_interaction_scores`); ``targets`` (soft, see :func:`outcome_targets`) act on L_global only: the
    local term stays the paper's."""
    gamma = _resolve_temperature(log_temperature, is_log=True, min_t=min_temperature, max_t=max_temperature)
    g = global_infonce(
        c_tau, c_l, gamma.log(), spec_ids, min_temperature=min_temperature, max_temperature=max_temperature,
        targets=targets,
    )
    loc = local_alignment_loss(
        Z, z_mask, E, e_mask, beta=beta, temperature=local_temperature, spec_ids=spec_ids,
        chunk_elements=chunk_elements,
    )
    return AlignmentLossOutput(total=g + local_weight * loc, global_loss=g, local_loss=loc, temperature=gamma.detach())


class AlignmentLoss(nn.Module):
    """The alignment objective with its learnable global temperature (a module so the optimiser sees gamma).

    ``forward(c_tau, c_l, Z, z_mask, E, e_mask, *, spec_ids=None, targets=None) -> AlignmentLossOutput``; shapes as in
    :func:`alignment_loss`.
    """

    def __init__(self, config: AlignmentLossConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else AlignmentLossConfig()
        self.temperature = LearnableTemperature(
            self.config.init_temperature,
            min_temperature=self.config.min_temperature,
            max_temperature=self.config.max_temperature,
            learnable=self.config.learnable_temperature,
        )

    def forward(
        self,
        c_tau: Tensor,
        c_l: Tensor,
        Z: Tensor,
        z_mask: Tensor | None,
        E: Tensor,
        e_mask: Tensor | None,
        *,
        spec_ids: Tensor | None = None,
        targets: Tensor | None = None,
    ) -> AlignmentLossOutput:
        cfg = self.config
        return alignment_loss(
            c_tau, c_l, Z, z_mask, E, e_mask, self.temperature, targets=targets,
            spec_ids=spec_ids, beta=cfg.beta, local_temperature=cfg.local_temperature,
            local_weight=cfg.local_weight, min_temperature=cfg.min_temperature,
            max_temperature=cfg.max_temperature, chunk_elements=cfg.chunk_elements,
        )
