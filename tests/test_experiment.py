"""The experiment driver end to end at a toy budget: every variant trained, evaluated and analysed; results reused."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from t3dp_sim.experiment import EVAL_SEED_OFFSET, VARIANT_ORDER, run_experiment
from test_train_pipeline import tiny_pipeline
from toy_data import write_toy_dataset

pytestmark = pytest.mark.usefixtures("torch_one_thread")
#: The baseline, the method and the oracle: every kind of run (no text, aligned text, parsed spec) at a third of
#: the cost of all five; raw and global take the same code paths as fine and none (tests/test_train_pipeline.py).
VARIANTS = ("none", "fine", "spec")


def toy_budget():
    """The tiny pipeline at a fraction of its steps: this test checks the driver (runs, reuse, tables), not
    training; tests/test_train_pipeline.py checks that the losses fall."""
    cfg = tiny_pipeline()
    return replace(cfg, behavior=replace(cfg.behavior, steps=20, eval_every=10),
                   align=replace(cfg.align, steps=8, eval_every=8), policy=replace(cfg.policy, steps=20, eval_every=20))


@pytest.mark.slow
def test_experiment_trains_evaluates_analyses_and_reuses(tmp_path):
    out = tmp_path / "exp"
    write_toy_dataset(out / "data" / "move_pill_bottle_train.zarr")  # stands in for the 20 expert demos
    kw = dict(task="move_pill_bottle", out=out, budget=toy_budget(), variants=VARIANTS, episodes=1, max_steps=40,
              probe_steps=100, probe_sources=2, demo_starts=1, progress=False)
    summary = run_experiment(eval_train=False, **kw)
    assert summary["budget"] == "custom" and summary["seeds"] == [0]
    assert list(summary["variants"]) == list(VARIANTS)
    for v, entry in summary["variants"].items():
        assert "train" not in entry
        record = json.loads((out / "runs" / "seed0" / v / "result.json").read_text())
        assert entry["heldout"]["success_rate"]["mean"] == record["eval"]["heldout"]["success_rate"]  # one seed: its own
        assert ("geometry" in entry) == (v != "none")
    # the stage II losses say how far each alignment got: global for both aligned variants, local for fine only
    assert "stage2_loss" not in summary["variants"]["none"] and "stage2_loss" not in summary["variants"]["spec"]
    fine_losses = summary["variants"]["fine"]["stage2_loss"]
    assert set(fine_losses) == {"global", "local"} and all(d["last"]["mean"] > 0 for d in fine_losses.values())
    assert set(summary["action_probe_mae"]) == {"state_only", "fine", "spec"}
    # every run is evaluated on held-out and dev, with an evaluation seed that no training run uses
    assert all("dev" in e and "success_ci95" in e["heldout"] for e in summary["variants"].values())
    record = json.loads((out / "runs" / "seed0" / "fine" / "result.json").read_text())
    assert record["eval_seed"] == EVAL_SEED_OFFSET and record["eval"]["dev"]["split"] == "dev"
    assert set(summary["paired_differences"]["heldout"]) == {"spec-fine"}  # the pairs of PAIRED whose variants ran
    assert json.loads((out / "results.json").read_text())["variants"].keys() == summary["variants"].keys()
    table = (out / "results.md").read_text()
    assert "fine (T3DP)" in table and "DP3 (none)" in table and "oracle (spec)" in table and "Stage II training loss" in table
    assert "| spec-fine |" in table
    assert "action probe on seed 0's encoders" in table  # the probe reads one seed's conditions: say which
    assert (out / "success.png").stat().st_size > 0 and (out / "target_map.png").stat().st_size > 0
    trained = {v: (out / "runs" / "seed0" / v / "trained.json").stat().st_mtime_ns for v in VARIANTS}
    # a second call adds the training-split evaluation to the finished runs without training again
    again = run_experiment(eval_train=True, **kw)
    assert all("train" in e for e in again["variants"].values())
    assert {v: (out / "runs" / "seed0" / v / "trained.json").stat().st_mtime_ns for v in VARIANTS} == trained
    assert again["variants"]["fine"]["heldout"] == summary["variants"]["fine"]["heldout"]
    with pytest.raises(ValueError, match="unknown budget"):
        run_experiment(task="move_pill_bottle", out=out, budget="huge", progress=False)


def _subparser(parser, *names):
    for name in names:
        parser = next(a for a in parser._actions if a.dest.endswith("command")).choices[name]
    return parser


def test_cli_offers_every_budget_and_task():
    from t3dp.cli import build_parser
    from t3dp_core.tasks import TASKS
    from t3dp_sim.experiment import BUDGETS

    args = build_parser().parse_args(["experiment", "run", "--task", "reach", "--budget", "cpu_long_stage1"])
    assert (args.task, args.budget, args.seeds) == ("reach", "cpu_long_stage1", [0])
    choices = {a.dest: a.choices for a in _subparser(build_parser(), "experiment", "run")._actions}
    assert choices["budget"] is None and set(choices["task"]) == set(TASKS)  # budgets: checked by name, one-line error
    assert set(BUDGETS) >= {"cpu", "cpu_long_stage1", "cpu_all_demos", "cpu_long_stage3", "paper"}
    assert list(choices["variants"]) == list(VARIANT_ORDER)
