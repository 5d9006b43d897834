"""The policy's language condition c_l per variant, and the text side of a checkpoint or bundle.

Variants (all share one frozen behaviour encoder and one optimisation budget):

| variant | text encoder | trained in stage II | condition given to the policy |
|---|---|---|---|
| ``none``   | -                     | -                                 | nothing (the DP3 baseline, cond_dim 0) |
| ``raw``    | pretrained            | nothing                           | masked-mean pooled tokens (D_enc, 384 for MiniLM) |
| ``global`` | pretrained + LoRA     | LoRA + projection, L_global       | projected pooled tokens (256) |
| ``fine``   | pretrained + LoRA     | LoRA + projection, L_global + 0.25 L_local | projected pooled tokens (256) |
| ``soft``   | pretrained + LoRA     | as ``fine``, L_global with soft targets from the demos' outcomes | projected pooled tokens (256) |
| ``fine_num`` | as ``fine``, numerals read by value | as ``fine`` (and the numbers' direction) | projected pooled tokens (256) |
| ``global_num`` | as ``global``, numerals read by value | as ``global`` (and the numbers' direction) | projected pooled tokens (256) |
| ``raw_num`` | pretrained, numerals read by value | nothing (the numbers' direction is its seeded initialisation) | masked-mean pooled tokens (384) |
| ``readout`` | as ``raw_num`` | a ridge map from the pooled tokens to where the demos' tool ended | the predicted outcome in [-1, 1], tiled (48) |
| ``slots``  | ``raw_num``'s word table | a ridge map from each numeral and the word before it to the outcome | as ``readout`` (48) |
| ``spec``   | - (the task's parser) | nothing                           | the parsed spec in [-1, 1] over the feasible box, tiled :data:`SPEC_TILE` x |

``spec`` is the **oracle ceiling**, not a method: it reads the numbers out of the instruction with the task's
parser (:meth:`t3dp_core.tasks.TaskSpec.parse_instruction`) and hands the policy a condition that varies
linearly, hence smoothly, with the target. Every results table reports it beside the language variants so that
execution failures (the oracle fails too) and representation failures (only language fails) are told apart.
The tiling only gives the few numbers the weight of a wide condition in the FiLM layers.

``soft`` is a method beyond the paper aimed at interpolation: one-hot contrastive targets push every training
instruction away from every other (the text space then separates the 17 training targets but does not order
them, and an unseen instruction lands anywhere between); soft targets from where the demonstrations ended make
neighbouring instructions neighbouring conditions. It still reads only language at run time.

``fine_num`` (beyond the paper) is ``fine`` with ``TextEncoderConfig.numbers: value``: every numeral is one
placeholder token whose embedding moves along a learned direction by its value (xVal's idea). With words as
tokens an unseen number is an unseen token, and alignment learns 17-20 training numbers apart; by value the
condition is a smooth function of the number, which is what the oracle shows a policy needs to interpolate. It
needs no task parser: any numeral in any instruction is read the same way, and the template decides what it means.
``global_num`` is its ablation without the local term: what ``fine_num`` - ``global_num`` measures is the paper's
token-by-segment alignment once numerals are read by value. ``raw_num`` is the ablation of all alignment: the
frozen encoder reading numerals by value along a direction nobody trained (a linear read-out of the target from
its pooled tokens errs 0.1-0.5 cm on reach and move_pill_bottle before any training, against 1.8-3.3 cm for the
trained ``fine_num``: stage II's contrastive separation bends the smooth map the value reading starts from).

``readout`` (beyond the paper, :mod:`t3dp_core.models.readout`) keeps ``raw_num``'s frozen encoder and fits, in
stage II, a linear map from its pooled tokens to the outcome each training demonstration reached; the policy gets
that prediction encoded as the oracle encodes the parsed target. It reads no parser and no labels but the demos.
``slots`` (also ours) fits the same read-out on what names each number instead of the pooled tokens: each
numeral's value paired with the input embedding of the word just before it. Fitted on template instructions it
reads the numbers in any order or wording that names them by the same words, so its text side, not the task's
template, decides which instructions the language node takes (:meth:`TextConditioner.check_instruction`), and it
refuses numbers named by words it never saw name numbers.

A text checkpoint folder holds ``text.json`` (variant, TextEncoderConfig, fingerprint) and, for trained
variants, ``text.safetensors`` (LoRA + projection tensors; for ``readout`` and ``slots`` the read-out's).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from safetensors.torch import save_file

from t3dp_core.checkpoint import read_json, read_safetensors

from t3dp_core.config import config_to_dict, load_config
from t3dp_core.models.readout import CONTEXTS_KEY, OUTCOME_TILE, OutcomeReadout, box_condition, box_value, numeral_word_features
from t3dp_core.models.readout import KEYS as READOUT_KEYS
from t3dp_core.models.text_encoder import TextEncoder, TextEncoderConfig
from t3dp_core.models.variants import VARIANTS, Variant
from t3dp_core.tasks import InstructionError, TaskSpec, get_task


#: Copies of each normalised specification value in the ``spec`` condition (cond_dim = SPEC_TILE * task dim).
SPEC_TILE = OUTCOME_TILE

TEXT_META = "text.json"
TEXT_WEIGHTS = "text.safetensors"


class ConditionError(ValueError):
    """A text checkpoint is missing, inconsistent, or asked for an unknown variant."""


def get_variant(name: str) -> Variant:
    if name not in VARIANTS:
        raise ConditionError(f"unknown variant {name!r}; choose from {', '.join(VARIANTS)}")
    return VARIANTS[name]


class TextConditioner:
    """Instruction -> condition vector for one variant (frozen; inference only)."""

    def __init__(self, variant: Variant, encoder: TextEncoder | None, *, task: str | None = None,
                 readout: OutcomeReadout | None = None) -> None:
        if variant.uses_text and encoder is None:
            raise ConditionError(f"variant {variant.name!r} needs a text encoder")
        if variant.reads_spec and task is None:
            raise ConditionError(f"variant {variant.name!r} needs the task whose instructions it parses")
        if variant.reads_outcome and variant.readout_features == "numeral_words" and readout is not None and readout.contexts is None:
            # without them it would read numbers named by any word, and refuse nothing
            raise ConditionError(f"variant {variant.name!r}: its read-out must keep the words that named the training "
                                 "instructions' numbers (OutcomeReadout.fit(contexts=...), readout.contexts in text.safetensors)")
        self.variant = variant
        self.encoder = encoder
        self.task: TaskSpec | None = get_task(task) if variant.reads_spec and task is not None else None
        #: ``readout``: the fitted outcome read-out (None until stage II fits it, :meth:`with_readout`).
        self.readout = readout if variant.reads_outcome else None
        self._cache: dict[str, np.ndarray] = {}

    def _fitted_readout(self) -> OutcomeReadout:
        if self.readout is None:
            raise ConditionError(f"variant {self.variant.name!r}: the outcome read-out is not fitted (stage II fits it)")
        return self.readout

    def readout_inputs(self, instruction: str) -> tuple[np.ndarray, list[int] | None]:
        """What the outcome read-out reads from ``instruction`` (the variant's ``readout_features``): the feature
        vector and, for ``numeral_words``, the token ids of the words naming its numbers (None for ``pooled``)."""
        if self.encoder is None or not self.variant.reads_outcome:
            raise ConditionError(f"variant {self.variant.name!r} has no outcome read-out")
        if self.variant.readout_features == "numeral_words":
            read = self.encoder.numeral_words(instruction)
            return numeral_word_features(read.words, read.values, scale=self.encoder.config.number_scale), read.before
        return self.encoder.embed([instruction], projected=False)[0].detach().cpu().numpy(), None

    def fit_readout(self, instructions: Sequence[str], outcomes: np.ndarray) -> tuple[TextConditioner, dict[str, float]]:
        """Stage II of ``readout`` / ``slots``: the read-out fitted from what this variant reads of each instruction
        (:meth:`readout_inputs`, each distinct one read once) to its (N, K) outcome [m] (the penalty by leave-one-out
        CV). Returns this conditioner with it (:meth:`with_readout`) and the fit's figures: ``instructions``
        (distinct), ``ridge_alpha``, ``train_readout_cm`` (mean error on the fitted rows)."""
        read = {t: self.readout_inputs(t) for t in dict.fromkeys(instructions)}
        features = np.stack([read[t][0] for t in instructions])
        contexts = [read[t][1] for t in instructions]
        readout, alpha = OutcomeReadout.fit(features, outcomes, contexts=None if contexts[0] is None else contexts)
        error_cm = float(np.linalg.norm(readout.predict(features) - np.asarray(outcomes, np.float64), axis=1).mean() * 100.0)
        return self.with_readout(readout), {"instructions": len(read), "ridge_alpha": alpha, "train_readout_cm": error_cm}

    def with_readout(self, readout: OutcomeReadout) -> TextConditioner:
        """This ``readout`` conditioner with its fitted read-out (same encoder)."""
        if not self.variant.reads_outcome:
            raise ConditionError(f"variant {self.variant.name!r} has no outcome read-out")
        return TextConditioner(self.variant, self.encoder, readout=readout)

    @property
    def cond_dim(self) -> int:
        if self.task is not None:
            return SPEC_TILE * self.task.dim
        if self.encoder is None:
            return 0
        if self.variant.reads_outcome:
            return self._fitted_readout().cond_dim
        return self.encoder.config.proj_dim if self.variant.projected else self.encoder.hidden_size

    @property
    def fingerprint(self) -> str:
        """16 hex digits over everything that shapes the condition (variant + encoder + LoRA + projection)."""
        import hashlib

        encoder = self.encoder.fingerprint() if self.encoder is not None else ""
        if self.task is not None:
            encoder = f"{self.task.name}:{self.task.spec_low}:{self.task.spec_high}:{SPEC_TILE}"
        if self.readout is not None:
            h = hashlib.sha256()
            for key, t in self.readout.state_dict().items():
                h.update(key.encode())
                h.update(t.numpy().tobytes())
            encoder = f"{encoder}:readout:{h.hexdigest()}"
        return hashlib.sha256(f"{self.variant.name}:{encoder}".encode()).hexdigest()[:16]

    def embed(self, instruction: str) -> np.ndarray:
        """(cond_dim,) float32 condition for one instruction (cached).

        ``spec``: raises :class:`t3dp_core.tasks.InstructionError` for an instruction its task cannot parse
        (feasibility is the language node's check, not the condition's); ``slots``: its subclass
        :class:`t3dp_core.models.readout.UnreadInstructionError` for one whose numbers other words name.
        """
        if self.task is not None:
            if instruction not in self._cache:
                spec = self.task.parse_instruction(instruction, check_feasible=False)
                self._cache[instruction] = box_condition(spec, np.asarray(self.task.spec_low), np.asarray(self.task.spec_high))
            return self._cache[instruction]
        if self.encoder is None:
            return np.zeros(0, np.float32)
        if self.variant.reads_outcome and instruction not in self._cache:
            readout = self._fitted_readout()
            features, ids = self.readout_inputs(instruction)
            if ids is not None:
                readout.check_contexts(ids, instruction=instruction, name=self.encoder.tokenizer.convert_ids_to_tokens)
            self._cache[instruction] = readout.condition(features)
        if instruction not in self._cache:
            vec = self.encoder.embed([instruction], projected=self.variant.projected)[0]
            self._cache[instruction] = vec.detach().cpu().numpy().astype(np.float32)
        return self._cache[instruction]

    @property
    def reads_wording(self) -> bool:
        """Whether this text side reads an instruction's numbers in any wording that names them (``slots``), so it,
        not the task's template, decides which instructions it takes (:meth:`check_instruction`)."""
        return self.readout is not None and self.variant.reads_wording

    def named_numbers(self, instruction: str) -> list[tuple[str, float, str]]:
        """``slots``: each numeral of ``instruction`` in reading order as (the word before it, its value, the token
        after it), the words spelled as the tokenizer's tokens (``("x", 31.0, "cm")``); a special token (the end
        after a trailing numeral, the start before a leading one) is ``""``."""
        if not self.reads_wording:
            raise ConditionError(f"variant {self.variant.name!r} does not read numbers by the words that name them")
        read = self.encoder.numeral_words(instruction)
        tok = self.encoder.tokenizer
        special = set(tok.all_special_ids) - {self.encoder.number_token_id}

        def spell(i: int) -> str:
            return "" if i in special else tok.convert_ids_to_tokens(i)

        return [(spell(b), float(v), spell(a)) for b, v, a in zip(read.before, read.values, read.after)]

    def check_instruction(self, instruction: str, task: TaskSpec | None = None) -> None:
        """``slots``: raise :class:`t3dp_core.tasks.InstructionError` unless the read-out can read ``instruction``
        (:class:`t3dp_core.models.readout.UnreadInstructionError` naming the words) and reads it inside the range
        the demonstrations covered (:attr:`OutcomeReadout.low` .. ``high``: the training outcomes' range widened
        by :data:`t3dp_core.models.readout.MARGIN` on each side, and at least ``MIN_RANGE_M``); with ``task``, also
        unless its numbers, by the words that name them, are a feasible specification in the task's unit
        (:meth:`TaskSpec.check_named_numbers`) - together the check the template's parse and feasibility are for
        the other variants. A no-op for a text side that does not read wording."""
        if not self.reads_wording:
            return
        readout = self._fitted_readout()
        outcome = box_value(self.embed(instruction), readout.low, readout.high)  # refuses numbers named by other words
        if task is not None:
            task.check_named_numbers(self.named_numbers(instruction), instruction=instruction)
        outside = [(k, v, lo, hi) for k, (v, lo, hi) in enumerate(zip(outcome, readout.low, readout.high)) if not lo <= v <= hi]
        if outside:
            k, v, lo, hi = outside[0]
            raise InstructionError(f"instruction {instruction!r} reads as the tool ending at {_cm(outcome)} cm in base_link: "
                                   f"coordinate {'xyz'[k] if k < 3 else k} = {100 * v:.1f} cm is outside the range the "
                                   f"demonstrations covered, {100 * lo:.1f} .. {100 * hi:.1f} cm")

    def describe(self, instruction: str) -> str | None:
        """What ``readout`` read from ``instruction`` (the predicted outcome, for an operator's log), None for the
        other variants (their condition is not a readable quantity)."""
        if self.readout is None:
            return None
        outcome = box_value(self.embed(instruction), self.readout.low, self.readout.high)
        return f"read as the tool ending at {_cm(outcome)} cm in base_link"

    def save(self, directory: str | os.PathLike) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        meta = {"variant": self.variant.name, "fingerprint": self.fingerprint, "cond_dim": self.cond_dim}
        if self.task is not None:
            meta["task"] = self.task.name
        if self.encoder is not None:
            meta["text_encoder"] = config_to_dict(self.encoder.config)
            meta["has_lora"] = bool(self.encoder.has_lora)
            if self.variant.trains_text:
                save_file(self.encoder.text_state_dict(), str(directory / TEXT_WEIGHTS))
            elif self.variant.reads_outcome:
                save_file(self._fitted_readout().state_dict(), str(directory / TEXT_WEIGHTS))
        (directory / TEXT_META).write_text(json.dumps(meta, indent=2))
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike, *, merge_lora: bool = True) -> TextConditioner:
        directory = Path(directory)
        meta_path = directory / TEXT_META
        if not meta_path.is_file():
            raise ConditionError(f"{directory}: missing {TEXT_META}")
        meta = read_json(meta_path, what="text side metadata")
        if "variant" not in meta:
            raise ConditionError(f"{meta_path}: lacks 'variant'")
        variant = get_variant(meta["variant"])
        if variant.reads_spec and "task" not in meta:
            raise ConditionError(f"{directory}: variant {variant.name!r} needs 'task' in {TEXT_META}")
        encoder = None
        if variant.uses_text:
            encoder = TextEncoder.from_config(load_config(TextEncoderConfig, meta["text_encoder"]))
            if variant.trains_text:
                weights = directory / TEXT_WEIGHTS
                if not weights.is_file():
                    raise ConditionError(f"{directory}: variant {variant.name!r} needs {TEXT_WEIGHTS}")
                encoder.load_text_state_dict(read_safetensors(weights))
            if merge_lora:
                encoder.merge_lora()
        readout = None
        if variant.reads_outcome:
            weights = directory / TEXT_WEIGHTS
            if not weights.is_file():
                raise ConditionError(f"{directory}: variant {variant.name!r} needs {TEXT_WEIGHTS} (its outcome read-out)")
            try:
                readout = OutcomeReadout.from_state_dict({k: v for k, v in read_safetensors(weights).items() if k in (*READOUT_KEYS, CONTEXTS_KEY)})
            except ValueError as exc:
                raise ConditionError(f"{weights}: {exc}") from None
        out = cls(variant, encoder, task=meta.get("task") if variant.reads_spec else None, readout=readout)
        if out.fingerprint != meta["fingerprint"]:
            raise ConditionError(
                f"{directory}: the loaded text encoder has fingerprint {out.fingerprint} but the checkpoint was saved "
                f"with {meta['fingerprint']} (different base weights or a damaged file)"
            )
        return out


def _cm(point: np.ndarray) -> str:
    """A point [m] as ``(x, y, z)`` in cm, one decimal."""
    return "(" + ", ".join(f"{100 * v:.1f}" for v in point) + ")"


def build_conditioner(variant: str, text_config: TextEncoderConfig | None = None, *, task: str | None = None) -> TextConditioner:
    """A fresh (untrained) conditioner: pretrained encoder, LoRA added for trainable variants; ``task`` for ``spec``."""
    v = get_variant(variant)
    if not v.uses_text:
        return TextConditioner(v, None, task=task)
    text_config = text_config or TextEncoderConfig()
    if text_config.numbers != v.numbers:
        text_config = dataclasses.replace(text_config, numbers=v.numbers)
    enc = TextEncoder.from_config(text_config)
    if v.trains_text:
        enc.add_lora()
    return TextConditioner(v, enc)
