"""The shared training loop (t3dp_core.training.loop): what a user relies on when training any stage.

Resume from ``last`` ends with the weights of the uninterrupted run; the best checkpoint follows the metric's
direction; the three stages return results with the same fields; a non-main DDP rank writes no file.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from t3dp_core.training import distributed
from t3dp_core.training.common import load_trainer_state, save_trainer_state
from t3dp_core.training.distributed import DistContext
from t3dp_core.training.loop import Evaluation, LoopConfig, StageHooks, StageResult, run_loop

from test_train_pipeline import tiny_pipeline
from toy_data import write_toy_dataset

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@dataclasses.dataclass(frozen=True)
class SecondRank(DistContext):
    """Rank 1 of 2 without a process group: the collectives are the identity, nothing is wrapped."""

    world_size: int = 2
    rank: int = 1

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        return model

    def mean(self, value: float) -> float:
        return value

    def barrier(self) -> None:
        pass


class Interrupted(RuntimeError):
    """Raised by a test to stop a run mid-way, as a killed job would."""


class LinearStage:
    """A stage of its own for the loop's tests: y = w.x fitted with SGD on batches from the loop's generator,
    plus torch noise on the targets (so that both random streams matter). ``metrics`` scripts the evaluations."""

    def __init__(self, *, metrics: list[float] | None = None, stop_at: int | None = None) -> None:
        torch.manual_seed(0)
        self.model = torch.nn.Linear(3, 1)
        self.optimizer = torch.optim.SGD(self.model.parameters(), lr=0.1, momentum=0.9)
        self.metrics, self.stop_at, self.steps = metrics, stop_at, 0
        self.calls: dict[str, list[int]] = {"best": [], "last": [], "evaluate": [], "snapshot": []}

    def step(self, rng: np.random.Generator) -> dict[str, float]:
        self.steps += 1
        if self.steps == self.stop_at:
            raise Interrupted(f"stopped at step {self.steps}")
        x = torch.from_numpy(rng.standard_normal((8, 3)).astype(np.float32))
        y = x.sum(1, keepdim=True) + 0.1 * torch.randn(8, 1)
        loss = torch.nn.functional.mse_loss(self.model(x), y)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        return {"train": loss.item()}

    def evaluate(self, step: int, train: dict[str, float]) -> Evaluation:
        self.calls["evaluate"].append(step)
        metric = self.metrics[len(self.calls["evaluate"]) - 1] if self.metrics else train["train"]
        return Evaluation(metric=metric, row={"train": train["train"], "val": metric})

    def save_best(self, directory: Path, step: int, evaluation: Evaluation) -> None:
        self.calls["best"].append(step)
        directory.mkdir(parents=True, exist_ok=True)
        (directory / "best.json").write_text(json.dumps({"step": step, "metric": evaluation.metric}))

    def save_last(self, directory: Path, step: int, extra: dict) -> None:
        self.calls["last"].append(step)
        directory.mkdir(parents=True, exist_ok=True)
        save_file({k: v.contiguous() for k, v in self.model.state_dict().items()}, str(directory / "model.safetensors"))
        save_trainer_state(directory, optimizer=self.optimizer, scheduler=None, step=step, extra=extra)

    def load_last(self, directory: Path) -> tuple[int, dict]:
        self.model.load_state_dict(load_file(str(directory / "model.safetensors")))
        return load_trainer_state(directory, optimizer=self.optimizer, scheduler=None)

    def snapshot(self, step: int) -> None:
        self.calls["snapshot"].append(step)

    def hooks(self) -> StageHooks:
        return StageHooks(step=self.step, evaluate=self.evaluate, save_best=self.save_best, save_last=self.save_last,
                          load_last=self.load_last, snapshot=self.snapshot)


def loop_config(**kw) -> LoopConfig:
    base = dict(steps=10, eval_every=2, metric="val_loss", columns=("train", "val"), rng_seed=lambda start: [7, start],
                desc="test", plot_title="test")
    return LoopConfig(**{**base, **kw})


def run(stage: LinearStage, out: Path, *, ctx: DistContext | None = None, resume: bool = False, **kw):
    return run_loop(out=out, config=loop_config(**kw), hooks=stage.hooks(), ctx=ctx or DistContext(), resume=resume, progress=False)


def test_resume_from_last_ends_with_the_weights_of_the_uninterrupted_run(tmp_path):
    whole = LinearStage()
    run(whole, tmp_path / "whole", steps=9, eval_every=3)
    with pytest.raises(Interrupted):
        run(LinearStage(stop_at=5), tmp_path / "cut", steps=9, eval_every=3)  # last/ holds step 3
    resumed = LinearStage()
    outcome = run(resumed, tmp_path / "cut", steps=9, eval_every=3, resume=True)
    assert resumed.steps == 6 and outcome.steps == 9  # steps 4..9, not 1..9
    a, b = load_file(str(tmp_path / "whole" / "last" / "model.safetensors")), load_file(str(tmp_path / "cut" / "last" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "cut" / "loss.csv").read_text() == (tmp_path / "whole" / "loss.csv").read_text()


@pytest.mark.parametrize(("direction", "best_step", "saved"), [("min", 8, [2, 4, 8]), ("max", 10, [2, 10])])
def test_best_checkpoint_follows_the_metric_direction(tmp_path, direction, best_step, saved):
    metrics = [3.0, 1.0, 2.0, 0.5, 4.0]  # at steps 2, 4, 6, 8, 10
    stage = LinearStage(metrics=metrics)
    outcome = run(stage, tmp_path, direction=direction, metric="score")
    assert stage.calls["best"] == saved and stage.calls["last"] == [2, 4, 6, 8, 10]
    assert outcome.best_step == best_step and outcome.best_metric == metrics[best_step // 2 - 1]
    assert json.loads((tmp_path / "best" / "best.json").read_text())["step"] == best_step
    trainer = json.loads((tmp_path / "last" / "trainer.json").read_text())
    assert trainer["extra"]["best_score"] == outcome.best_metric and trainer["extra"]["best_step"] == best_step
    # a resumed run keeps the best it had: a later, worse evaluation does not replace it
    again = LinearStage(metrics=[10.0 if direction == "min" else -10.0])
    outcome = run(again, tmp_path, direction=direction, metric="score", steps=12, resume=True)
    assert again.calls["best"] == [] and outcome.best_step == best_step


def test_evaluates_every_eval_every_steps_and_at_the_last(tmp_path):
    stage = LinearStage()
    run(stage, tmp_path, steps=7, eval_every=3, snapshot_steps=frozenset({2, 7}))
    assert stage.calls["evaluate"] == [3, 6, 7] and stage.calls["snapshot"] == [2, 7]
    rows = (tmp_path / "loss.csv").read_text().splitlines()
    assert rows[0] == "step,train,val" and [r.split(",")[0] for r in rows[1:]] == ["3", "6", "7"]
    assert (tmp_path / "loss.png").is_file()
    with pytest.raises(ValueError, match="eval_every"):
        loop_config(eval_every=0)
    with pytest.raises(ValueError, match="direction"):
        loop_config(direction="lower")


def test_a_non_main_rank_writes_no_file(tmp_path):
    stage = LinearStage()
    outcome = run(stage, tmp_path / "out", ctx=SecondRank(), snapshot_steps=frozenset({4}))
    assert not (tmp_path / "out").exists()
    assert stage.calls["evaluate"] == [2, 4, 6, 8, 10]  # it still steps and evaluates (the collectives need it) ...
    assert stage.calls["best"] == stage.calls["last"] == stage.calls["snapshot"] == []  # ... but saves nothing
    assert outcome.steps == 10 and outcome.best_metric is None and outcome.loss_csv is None


# --- the three stages on the tests' toy data --------------------------------------------------------------


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy") / "toy.zarr")


@pytest.fixture(scope="module")
def behavior_best(toy, tmp_path_factory):
    from t3dp_core.training.behavior import train_behavior

    out = tmp_path_factory.mktemp("behavior")
    return train_behavior(dataset=toy, out=out, config=dataclasses.replace(tiny_pipeline().behavior, steps=2, eval_every=1), progress=False)


@pytest.mark.slow
def test_stage3_resume_ends_with_the_weights_of_the_uninterrupted_run(toy, tmp_path, monkeypatch):
    """The real case: schedule, EMA, optimiser, batches and diffusion noise all continue where ``last`` left them."""
    from t3dp_core.training import policy

    cfg = dataclasses.replace(tiny_pipeline().policy, variant="none", steps=6, eval_every=3)
    policy.train_policy(dataset=toy, text=None, out=tmp_path / "whole", config=cfg, progress=False)
    real, calls = policy.train_step, []

    def step_then_stop(*args, **kw):
        calls.append(1)
        if len(calls) == 5:
            raise Interrupted("stopped at step 5")
        return real(*args, **kw)

    monkeypatch.setattr(policy, "train_step", step_then_stop)
    with pytest.raises(Interrupted):
        policy.train_policy(dataset=toy, text=None, out=tmp_path / "cut", config=cfg, progress=False)  # last/ holds step 3
    monkeypatch.setattr(policy, "train_step", real)
    result = policy.train_policy(dataset=toy, text=None, out=tmp_path / "cut", config=cfg, resume=True, progress=False)
    assert result.steps == 6
    for name in ("last/model.safetensors", "last/ema.safetensors", "last/optimizer.safetensors", "best/model.safetensors",
                 "bundle/policy.safetensors"):
        a, b = load_file(str(tmp_path / "whole" / name)), load_file(str(tmp_path / "cut" / name))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    assert (tmp_path / "cut" / "loss.csv").read_text() == (tmp_path / "whole" / "loss.csv").read_text()


@pytest.mark.slow
def test_the_three_stages_return_the_same_fields(toy, behavior_best, tmp_path):
    from t3dp_core.training.align import train_align
    from t3dp_core.training.policy import train_policy

    cfg = tiny_pipeline()
    align = train_align(dataset=toy, behavior=behavior_best.best, out=tmp_path / "a", config=dataclasses.replace(cfg.align, steps=2, eval_every=1),
                        progress=False)
    pol = train_policy(dataset=toy, text=align.best, out=tmp_path / "p", config=dataclasses.replace(cfg.policy, steps=2, eval_every=1),
                       progress=False)
    results = {"behavior": behavior_best, "align": align, "policy": pol}
    for stage, r in results.items():
        assert isinstance(r, StageResult) and r.stage == stage and r.rank == 0
        assert r.best.is_dir() and (r.last / "trainer.json").is_file() and (r.last / "rng.safetensors").is_file()
        assert r.steps == 2 and r.best_step in (1, 2) and np.isfinite(r.best_metric) and r.seconds > 0
        d = json.loads(json.dumps(r.to_dict()))  # what ``t3dp train STAGE`` prints
        assert d[f"best_{r.metric}"] == d["best_metric"] == r.best_metric and d["best"] == str(r.best)
        assert d["final_train_loss"] is not None and Path(d["loss_csv"]).is_file()
    assert [r.metric for r in results.values()] == ["val_loss", "score", "val_loss"]
    common = {frozenset(r.to_dict()) - frozenset(r.extra) - {f"best_{r.metric}"} for r in results.values()}
    assert common == {frozenset(f.name for f in dataclasses.fields(StageResult)) - {"extra"}}  # the same keys, besides extra
    assert Path(pol.extra["bundle"]).is_dir() and pol.extra["variant"] == align.extra["variant"] == "fine"


@pytest.mark.slow
def test_non_main_ranks_of_every_stage_write_no_file(toy, behavior_best, tmp_path, monkeypatch):
    from t3dp_core.training.align import train_align
    from t3dp_core.training.behavior import train_behavior
    from t3dp_core.training.policy import train_policy

    monkeypatch.setattr(distributed, "setup", lambda device="cpu": SecondRank())
    cfg = tiny_pipeline()
    results = [
        train_behavior(dataset=toy, out=tmp_path / "b", config=dataclasses.replace(cfg.behavior, steps=2, eval_every=1), progress=False),
        train_align(dataset=toy, behavior=behavior_best.best, out=tmp_path / "a", config=dataclasses.replace(cfg.align, steps=2), progress=False),
        train_policy(dataset=toy, text=None, out=tmp_path / "p",
                     config=dataclasses.replace(cfg.policy, variant="none", steps=2, eval_every=1, snapshot_steps=(1,)), progress=False),
    ]
    assert list(tmp_path.iterdir()) == []
    assert [r.rank for r in results] == [1, 1, 1] and all(r.best_metric is None and r.to_dict()["rank"] == 1 for r in results)
