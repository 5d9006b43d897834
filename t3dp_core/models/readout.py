"""The ``readout`` variant's text side (ours, not the paper's): a linear read-out of the demonstrated outcome.

Frozen MiniLM reading numerals by value (``TextEncoderConfig.numbers: value``) already holds the target almost
linearly: a ridge fit from its pooled tokens to the target errs 0.1-0.5 cm on unseen reach and move_pill_bottle
instructions before any training, while contrastive alignment (stage II of ``fine`` / ``fine_num``) bends that map
(1.8-3.3 cm on reach), and a policy handed the whole 384-d vector learns its 20 training instructions apart in
directions the target does not explain. ``readout`` fits, in stage II, a ridge map from the pooled tokens of each
training instruction to where its demonstration's tool ended (forward kinematics of the last joint state, in
``base_link`` [m]: the outcome the ``soft`` variant also uses), and hands the policy that predicted outcome in the
oracle's encoding (scaled to [-1, 1] over the training outcomes' range, tiled). It needs no task parser and no
labels beyond the demonstrations: at run time it reads only language.

The ridge penalty is chosen by leave-one-out cross-validation over ``ALPHAS`` (scikit-learn's ``RidgeCV``, the
one the geometry read-out uses: :func:`t3dp_core.analysis.geometry.specification_readout_cm`).

What the ridge reads (:data:`ReadoutFeatures`, the variant's ``readout_features``): ``readout`` reads the pooled
contextual tokens, which hold the numbers linearly only in the wording it was fitted on (a reworded, reordered or
terse instruction reads 3-34 cm off on the dev split: results/session25). ``slots`` (also ours) reads each numeral's
value paired with the input embedding of the word just before it (:func:`numeral_word_features`): the map learns
from the demonstrations which word names which coordinate, and is blind to the numerals' order and the other
words. Contextual embeddings of those words were screened too and carry the numerals' position into the fit (the
swapped order reads 2.6-3.0 cm off). A ``slots`` read-out keeps the words it saw name numbers
(:attr:`OutcomeReadout.contexts`) and refuses an instruction whose numbers are named by other words, or by more or
fewer of them, rather than guess (:class:`UnreadInstructionError`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from t3dp_core.tasks import InstructionError

#: What a read-out's ridge reads: ``pooled`` the frozen encoder's mean contextual token (``readout``),
#: ``numeral_words`` each numeral's value with the word before it (``slots``; :func:`numeral_word_features`).
ReadoutFeatures = Literal["pooled", "numeral_words"]

#: Ridge penalties tried by leave-one-out cross-validation.
ALPHAS = np.logspace(-4, 3, 15)
#: Copies of each normalised value in a box condition (:func:`box_condition`: the oracle's parsed target and
#: ``readout``'s predicted outcome), so a few numbers weigh like a wide condition in the FiLM layers.
OUTCOME_TILE = 16
#: The encoding's range per outcome dimension: the training outcomes' min-max widened by this fraction on each
#: side, and at least ``MIN_RANGE_M`` (a dimension the demonstrations barely vary, the placement tasks' final
#: tool height, is not blown up to [-1, 1]).
MARGIN = 0.1
MIN_RANGE_M = 0.02
#: text.safetensors keys.
KEYS = ("readout.weight", "readout.bias", "readout.low", "readout.high")
#: text.safetensors key of a ``slots`` read-out's accepted context words (optional).
CONTEXTS_KEY = "readout.contexts"


class UnreadInstructionError(InstructionError):
    """An instruction whose numbers a ``slots`` read-out cannot assign: named by words that never named a number in
    the training instructions, or by more or fewer of them."""


def numeral_word_features(words: np.ndarray, values: np.ndarray, *, scale: float) -> np.ndarray:
    """(n, H) unit input embeddings of the word before each numeral and (n,) the numerals' values -> (2H,) float64:
    ``[sum_i values_i / scale * words_i, sum_i words_i]``. A ridge over it is linear in each numeral's value with a
    slope and an offset set by the word that names it, whatever the numerals' order or the other words."""
    words, values = np.asarray(words, np.float64), np.asarray(values, np.float64)
    if words.ndim != 2 or values.shape != (words.shape[0],):
        raise ValueError(f"numeral_word_features: words must be (n, H) with values (n,), got {words.shape} and {values.shape}")
    return np.concatenate([(values[:, None] / scale * words).sum(0), words.sum(0)])


def context_key(ids: Sequence[int]) -> tuple[int, ...]:
    """The order-free key of an instruction's context words (token ids, sorted)."""
    return tuple(sorted(int(i) for i in ids))


def contexts_array(keys: Sequence[tuple[int, ...]]) -> np.ndarray:
    """Distinct context keys -> (M, n_max) int64, padded with -1 (the form saved in text.safetensors)."""
    keys = sorted(set(keys))
    width = max((len(k) for k in keys), default=0)
    return np.array([list(k) + [-1] * (width - len(k)) for k in keys], np.int64).reshape(len(keys), width)


def fit_ridge(features: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Ridge fit ``targets ~ features @ W.T + b`` with the penalty chosen by leave-one-out CV over :data:`ALPHAS`:
    (W (K, D), b (K,), alpha). Raises ValueError for fewer than 3 rows or mismatched rows."""
    from sklearn.linear_model import RidgeCV

    features, targets = np.asarray(features, np.float64), np.asarray(targets, np.float64)
    if features.ndim != 2 or targets.ndim != 2 or features.shape[0] != targets.shape[0] or features.shape[0] < 3:
        raise ValueError(f"a ridge read-out needs >= 3 matching rows, got features {features.shape} and targets {targets.shape}")
    model = RidgeCV(alphas=ALPHAS).fit(features, targets)
    return np.asarray(model.coef_, np.float64), np.asarray(model.intercept_, np.float64), float(model.alpha_)


def box_condition(value: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(K,) ``value`` in [-1, 1] over the box [low, high] (not clipped), tiled :data:`OUTCOME_TILE` times: float32
    (OUTCOME_TILE * K,). The encoding the oracle gives the parsed target and ``readout`` its predicted outcome."""
    unit = 2.0 * (np.asarray(value, np.float64) - low) / (np.asarray(high, np.float64) - low) - 1.0
    return np.tile(unit, OUTCOME_TILE).astype(np.float32)


def box_value(condition: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The (K,) value a :func:`box_condition` encodes (its first K entries mapped back onto [low, high])."""
    low = np.asarray(low, np.float64)
    unit = np.asarray(condition, np.float64)[: low.shape[0]]
    return low + (unit + 1.0) / 2.0 * (np.asarray(high, np.float64) - low)


@dataclass(frozen=True)
class OutcomeReadout:
    """Pooled text features (D,) -> predicted outcome [m] (K,) -> condition (OUTCOME_TILE * K,) in [-1, 1] over
    [low, high] (values outside it are not clipped: an instruction beyond the training range reads beyond)."""

    weight: np.ndarray  # (K, D)
    bias: np.ndarray  # (K,)
    low: np.ndarray  # (K,) [m]
    high: np.ndarray  # (K,) [m]
    #: ``slots``: (M, n) token ids of the words that named the numbers of the training instructions, one sorted row
    #: per distinct set (-1 padded; :func:`contexts_array`); None for ``readout`` (no check).
    contexts: np.ndarray | None = None

    def __post_init__(self) -> None:
        k = self.weight.shape[0] if self.weight.ndim == 2 else -1
        if k < 1 or any(np.shape(a) != (k,) for a in (self.bias, self.low, self.high)):
            raise ValueError(f"OutcomeReadout: weight must be (K, D) with bias, low, high (K,), got {self.weight.shape}, "
                             f"{np.shape(self.bias)}, {np.shape(self.low)}, {np.shape(self.high)}")
        if not all(np.isfinite(a).all() for a in (self.weight, self.bias, self.low, self.high)) or not (self.high > self.low).all():
            raise ValueError("OutcomeReadout: non-finite values, or high not above low")
        if self.contexts is not None and (self.contexts.ndim != 2 or self.contexts.shape[0] < 1):
            raise ValueError(f"OutcomeReadout: contexts must be (M >= 1, n) token ids, got {self.contexts.shape}")

    @property
    def cond_dim(self) -> int:
        return OUTCOME_TILE * self.weight.shape[0]

    @classmethod
    def fit(cls, features: np.ndarray, outcomes: np.ndarray, *,
            contexts: Sequence[Sequence[int]] | None = None) -> tuple[OutcomeReadout, float]:
        """Fit on (N, D) features and the (N, K) outcomes [m] of N demonstrations: (read-out, ridge alpha).
        ``contexts`` (``slots``): each demonstration's instruction's context-word ids, kept for :meth:`check_contexts`."""
        weight, bias, alpha = fit_ridge(features, outcomes)
        outcomes = np.asarray(outcomes, np.float64)
        lo, hi = outcomes.min(0), outcomes.max(0)
        mid, half = (lo + hi) / 2, np.maximum((hi - lo) * (1 + 2 * MARGIN), MIN_RANGE_M) / 2
        kept = None if contexts is None else contexts_array([context_key(c) for c in contexts])
        return cls(weight, bias, mid - half, mid + half, kept), alpha

    def check_contexts(self, ids: Sequence[int], *, instruction: str, name: Callable[[int], str]) -> None:
        """Raise :class:`UnreadInstructionError` unless the words naming ``instruction``'s numbers (token ids ``ids``,
        ``name`` spells one) are, in any order, a set that named the numbers of a training instruction. No-op
        without :attr:`contexts`."""
        if self.contexts is None:
            return
        key = context_key(ids)
        accepted = [tuple(int(i) for i in row if i >= 0) for row in self.contexts]
        if key in accepted:
            return
        spell = lambda k: ", ".join(repr(name(i)) for i in k) or "none"  # noqa: E731
        raise UnreadInstructionError(
            f"instruction {instruction!r}: its numbers are named by {spell(list(ids))}, but those of the training "
            f"instructions by {' or '.join(spell(k) for k in accepted)} (each once, in any order); the read-out cannot "
            "tell which quantity each number sets")

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(..., D) -> (..., K) predicted outcome [m] in base_link."""
        return np.asarray(features, np.float64) @ self.weight.T + self.bias

    def condition(self, features: np.ndarray) -> np.ndarray:
        """(D,) -> (cond_dim,) float32: the predicted outcome in [-1, 1] over [low, high], tiled."""
        return box_condition(self.predict(features), self.low, self.high)

    def state_dict(self) -> dict[str, torch.Tensor]:
        out = {key: torch.from_numpy(np.ascontiguousarray(a, np.float64)) for key, a in zip(KEYS, (self.weight, self.bias, self.low, self.high))}
        if self.contexts is not None:
            out[CONTEXTS_KEY] = torch.from_numpy(np.ascontiguousarray(self.contexts, np.int64))
        return out

    @classmethod
    def from_state_dict(cls, tensors: dict[str, torch.Tensor]) -> OutcomeReadout:
        missing = [k for k in KEYS if k not in tensors]
        if missing:
            raise ValueError(f"the outcome read-out lacks {missing}")
        contexts = tensors.get(CONTEXTS_KEY)
        return cls(*(tensors[k].detach().cpu().numpy().astype(np.float64) for k in KEYS),
                   None if contexts is None else contexts.detach().cpu().numpy().astype(np.int64))


__all__ = ["CONTEXTS_KEY", "OutcomeReadout", "ReadoutFeatures", "UnreadInstructionError", "box_condition", "box_value",
           "context_key", "fit_ridge", "numeral_word_features"]
