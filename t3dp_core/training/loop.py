"""The one training loop of the three stages, and the result every stage returns.

    outcome = run_loop(out=out, config=LoopConfig(steps=..., eval_every=..., metric="val_loss", ...), hooks=StageHooks(...),
                       ctx=ctx, resume=resume, progress=progress)

:func:`run_loop` owns what the stages share: the step counter, the evaluation every ``eval_every`` steps and at
the last step, the running mean of the training losses (averaged over DDP ranks), the choice of the best
checkpoint on one metric with a direction (``min``: lower is better, e.g. a loss), the ``last`` checkpoint after
every evaluation and ``--resume`` from it, the loss log (``OUT/loss.csv`` + ``OUT/loss.png``), the progress bar
and the rank guards: only the main rank writes files, logs or shows a bar; every rank steps, evaluates and joins
the collectives. Each stage supplies its step, its evaluation and its save/load functions (:class:`StageHooks`).

A small loop of our own rather than ``accelerate`` (not a dependency here): the three stages differ exactly in
what the loop delegates (their step, their evaluation, what a checkpoint holds), and DDP is already covered by
:mod:`t3dp_core.training.distributed`.

Resume is exact: ``OUT/last/rng.safetensors`` holds the batch generator's and torch's random state at the last
evaluation, so a run resumed from ``last`` draws what the uninterrupted run would have drawn (on the main rank;
other DDP ranks, and ``last`` folders written before this file existed, reseed from the resumed step).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from tqdm import tqdm

from t3dp_core.training.common import LossLog
from t3dp_core.training.distributed import DistContext

__all__ = ["Direction", "Evaluation", "LoopConfig", "LoopOutcome", "StageHooks", "StageName", "StageResult", "run_loop"]

Direction = Literal["min", "max"]
StageName = Literal["behavior", "align", "policy"]
STAGES: tuple[StageName, ...] = ("behavior", "align", "policy")
#: Random state of the last evaluation, beside ``trainer.json`` in ``OUT/last``.
RNG_FILE = "rng.safetensors"


@dataclass(frozen=True)
class Evaluation:
    """One evaluation: ``metric`` chooses the best checkpoint; ``row`` is its ``loss.csv`` row (column -> value, None = empty)."""

    metric: float
    row: Mapping[str, float | None]


@dataclass(frozen=True)
class StageHooks:
    """What one stage supplies to :func:`run_loop`.

    step(rng): one optimiser step drawing its batch from ``rng``; returns its losses by name (floats; the loop
        averages each over the steps since the last evaluation and over the DDP ranks).
    evaluate(step, train): the evaluation after ``step`` (``train``: those averaged training losses). Runs on every
        rank, so that every rank consumes the same random numbers.
    save_best(directory, step, evaluation): write the best checkpoint into ``directory`` (main rank only).
    save_last(directory, step, extra): write everything resume needs into ``directory``, with ``extra`` (the loop's
        state) in ``trainer.json`` (main rank only).
    load_last(directory): restore what ``save_last`` wrote; returns (step, extra).
    snapshot(step): write a snapshot at the steps of :attr:`LoopConfig.snapshot_steps` (main rank only), before
        that step's evaluation.
    """

    step: Callable[[np.random.Generator], Mapping[str, float]]
    evaluate: Callable[[int, Mapping[str, float]], Evaluation]
    save_best: Callable[[Path, int, Evaluation], None]
    save_last: Callable[[Path, int, dict[str, Any]], None]
    load_last: Callable[[Path], tuple[int, dict[str, Any]]]
    snapshot: Callable[[int], None] | None = None


@dataclass(frozen=True)
class LoopConfig:
    """The loop's schedule and bookkeeping.

    steps: optimiser steps in all (a resumed run continues up to it); eval_every: evaluate every this many steps
    and at the last one. metric / direction: the best checkpoint is the one whose evaluation has the lowest
    (``min``) or highest (``max``) metric; ``last/trainer.json`` keeps it as ``best_<metric>``. columns:
    ``loss.csv`` columns besides ``step``. rng_seed(start): the batch generator's seed words when a run starts at
    step ``start`` without saved random state. desc / plot_title: progress bar and ``loss.png`` titles.
    snapshot_steps: steps at which :attr:`StageHooks.snapshot` runs.
    """

    steps: int
    eval_every: int
    metric: str
    columns: tuple[str, ...]
    rng_seed: Callable[[int], Sequence[int]]
    desc: str
    plot_title: str
    direction: Direction = "min"
    snapshot_steps: frozenset[int] = frozenset()

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError(f"LoopConfig.steps must be >= 0, got {self.steps}")
        if self.eval_every < 1:
            raise ValueError(f"LoopConfig.eval_every must be >= 1, got {self.eval_every}")
        if self.direction not in ("min", "max"):
            raise ValueError(f"LoopConfig.direction must be 'min' or 'max', got {self.direction!r}")
        if not self.metric or not self.columns:
            raise ValueError("LoopConfig needs a metric name and at least one loss.csv column")

    @property
    def best_key(self) -> str:
        """The key of the best metric in ``last/trainer.json`` (``best_val_loss``, ``best_score``: what each stage wrote before this loop)."""
        return f"best_{self.metric}"

    def better(self, value: float, than: float) -> bool:
        return value < than if self.direction == "min" else value > than

    @property
    def worst(self) -> float:
        return math.inf if self.direction == "min" else -math.inf


@dataclass(frozen=True)
class LoopOutcome:
    """What :func:`run_loop` ends with. ``best_metric``/``best_step``: None where nothing was evaluated (or, for
    ``best_step``, where a ``last`` written before this loop did not record it, or on a non-main rank)."""

    steps: int
    best_metric: float | None
    best_step: int | None
    loss_csv: Path | None = None
    loss_png: Path | None = None
    series: Mapping[str, list[tuple[int, float]]] = field(default_factory=dict)

    def log_summary(self, column: str = "train") -> dict[str, Any]:
        """First and final value of ``column`` and the log's paths (the keys the stages always returned)."""
        points = self.series.get(column, [])
        return {"first_train_loss": points[0][1] if points else None, "final_train_loss": points[-1][1] if points else None,
                "loss_csv": None if self.loss_csv is None else str(self.loss_csv),
                "loss_png": None if self.loss_png is None else str(self.loss_png)}


@dataclass(frozen=True)
class StageResult:
    """What every stage returns, with the same fields for the three.

    best / last: checkpoint folders (``last`` None where the stage trains nothing: stage II ``raw``/``none``/``spec``).
    metric: the name of the value the best checkpoint is chosen on (``val_loss``; stage II ``score``: its validation
    loss, or its training loss where nothing is held back); best_metric: its best value (lower is better);
    best_step: the step it was reached at. steps: optimiser steps done in all; seconds: wall time of the call [s].
    rank: the DDP rank that returns it (non-main ranks write nothing and know no best: best_metric/best_step None).
    extra: what only this stage has (stage III: ``bundle``, ``snapshots``, ``params``, ``precision``; stages II/III:
    ``variant``, ``fingerprint``; all: the first/final training loss and the loss log's paths).
    """

    stage: StageName
    best: Path
    last: Path | None
    metric: str
    best_metric: float | None
    best_step: int | None
    steps: int
    seconds: float
    rank: int = 0
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.stage not in STAGES:
            raise ValueError(f"StageResult.stage must be one of {', '.join(STAGES)}, got {self.stage!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (paths as strings), with ``extra`` flattened in and the key each stage returned before this
        class (``best_val_loss`` for stages I and III, ``best_score`` for stage II: ``best_<metric>``)."""
        out: dict[str, Any] = {
            "stage": self.stage,
            "best": str(self.best),
            "last": None if self.last is None else str(self.last),
            "metric": self.metric,
            "best_metric": self.best_metric,
            "best_step": self.best_step,
            "steps": self.steps,
            "seconds": self.seconds,
            "rank": self.rank,
        }
        clash = sorted(set(out) & set(self.extra))
        if clash:
            raise ValueError(f"StageResult.extra repeats the fields {clash}")
        out.update(self.extra)
        if self.best_metric is not None:
            out[f"best_{self.metric}"] = self.best_metric
        return out


def _save_rng(directory: Path, rng: np.random.Generator) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        tensors.update({f"cuda.{i}": s for i, s in enumerate(torch.cuda.get_rng_state_all())})
    save_file(tensors, str(directory / RNG_FILE), metadata={"numpy": json.dumps(rng.bit_generator.state)})


def _load_rng(directory: Path, rng: np.random.Generator) -> bool:
    """Restore the state :func:`_save_rng` wrote into ``rng`` and torch; False where ``directory`` has none."""
    path = directory / RNG_FILE
    if not path.is_file():
        return False
    with safe_open(str(path), "pt") as f:
        rng.bit_generator.state = json.loads(f.metadata()["numpy"])
        torch.set_rng_state(f.get_tensor("torch"))
        cuda = [f.get_tensor(f"cuda.{i}") for i in range(sum(k.startswith("cuda.") for k in f.keys()))]
    if cuda and torch.cuda.is_available() and torch.cuda.device_count() == len(cuda):
        torch.cuda.set_rng_state_all(cuda)
    return True


def run_loop(*, out: str | os.PathLike, config: LoopConfig, hooks: StageHooks, ctx: DistContext, resume: bool,
             progress: bool) -> LoopOutcome:
    """Train from step 0 (or from ``OUT/last`` when ``resume`` and it exists) up to ``config.steps``.

    After every evaluation the main rank appends the ``loss.csv`` row, writes ``OUT/best`` when the metric beats
    the best so far, then ``OUT/last`` (the stage's state + the loop's: best metric and step, random state); at
    the end it redraws ``loss.png``. Non-main ranks write nothing and return no best."""
    if config.snapshot_steps and hooks.snapshot is None:
        raise ValueError("LoopConfig.snapshot_steps given but StageHooks.snapshot is None")
    out, step, best, best_step = Path(out), 0, config.worst, None
    last = out / "last"
    restoring = False
    if resume and (last / "trainer.json").is_file():
        step, extra = hooks.load_last(last)
        best = float(extra.get(config.best_key, config.worst))
        best_step = extra.get("best_step")
        restoring = ctx.is_main
    log = LossLog(out, columns=config.columns, resume=resume) if ctx.is_main else None
    rng = np.random.default_rng(list(config.rng_seed(step)))
    if restoring:
        _load_rng(last, rng)
    running: list[Mapping[str, float]] = []
    bar = tqdm(total=config.steps, initial=step, desc=config.desc, disable=not (progress and ctx.is_main))
    while step < config.steps:
        running.append(hooks.step(rng))
        step += 1
        bar.update(1)
        if step in config.snapshot_steps and ctx.is_main:
            hooks.snapshot(step)  # type: ignore[misc]  # checked above
        if step % config.eval_every == 0 or step == config.steps:
            train = {k: ctx.mean(float(np.mean([r[k] for r in running]))) for k in running[0]}
            running.clear()
            evaluation = hooks.evaluate(step, train)
            bar.set_postfix({k: f"{v:.4f}" for k, v in evaluation.row.items() if v is not None})
            if log is None:
                continue
            log.write(step, **evaluation.row)
            if config.better(evaluation.metric, best):
                best, best_step = evaluation.metric, step
                hooks.save_best(out / "best", step, evaluation)
            hooks.save_last(last, step, {config.best_key: best, "best_step": best_step})
            _save_rng(last, rng)
    bar.close()
    ctx.barrier()
    if log is None:
        return LoopOutcome(steps=step, best_metric=None, best_step=None)
    log.plot(config.plot_title)
    return LoopOutcome(steps=step, best_metric=None if best == config.worst else best, best_step=best_step,
                       loss_csv=log.csv_path, loss_png=log.png_path, series=log.read())
