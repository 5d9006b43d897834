"""Optimisation budgets of the three stages, identical for every variant: ``t3dp train all --budget NAME`` and
``t3dp experiment run --budget NAME`` read them here.

``cpu`` fits the 2-core development machine; ``paper`` is the paper's (500 / 375 / 300 epochs at batch 128 /
128 / 512) for a GPU. Each other entry says what it changes and on what evidence it was chosen.
"""

from __future__ import annotations

from dataclasses import replace

from t3dp_core.models.behavior import BehaviorEncoderConfig
from t3dp_core.models.dp3 import PolicyTrainConfig
from t3dp_core.training.align import AlignTrainConfig
from t3dp_core.training.behavior import BehaviorTrainConfig
from t3dp_core.training.pipeline import PipelineConfig
from t3dp_core.training.policy import PolicyStageConfig

_CPU = PipelineConfig(  # fits this 2-core machine
    behavior=BehaviorTrainConfig(window=8, batch_size=16, steps=400, lr=3e-4, eval_every=100, val_windows=128,
                                 encoder=BehaviorEncoderConfig()),
    align=AlignTrainConfig(batch_size=20, steps=150, lr=3e-4, eval_every=25),
    policy=PolicyStageConfig(preset="cpu", batch_size=32, steps=1500, eval_every=250, optim=PolicyTrainConfig(lr=3e-4, lr_warmup_steps=100)),
)

#: The budgets by name.
BUDGETS: dict[str, PipelineConfig] = {
    "cpu": _CPU,
    # ``cpu`` with stage I 4x longer (its validation loss was still falling at 400 steps: 0.0097 -> 0.0016 at 1600);
    # stages II-III unchanged, so ``none`` and ``raw`` (which never read stage I) are the ``cpu`` runs.
    "cpu_long_stage1": replace(_CPU, behavior=replace(_CPU.behavior, steps=1600, eval_every=200)),
    # ``cpu`` with stages II-III on all 20 training demos (``cpu`` holds 3 back for validation, so the text
    # encoder and the policy see 17 specifications): their checkpoint is chosen on the training loss instead.
    # Stage I is unchanged (the ``cpu`` encoder can be copied into OUT/behavior).
    "cpu_all_demos": replace(_CPU, align=replace(_CPU.align, val_fraction=0.0), policy=replace(_CPU.policy, val_fraction=0.0)),
    # ``cpu`` with stage III twice as long (3000 steps, ~32 epochs of move_pill_bottle): the step where the oracle's
    # and fine's training-specification success peaked on the session-5 curve (1500 / 3000 / 4500 / 6000 steps,
    # train and dev splits only; docs/results.md). Longer did not help: the oracle's dev success stayed at 40 %.
    "cpu_long_stage3": replace(_CPU, policy=replace(_CPU.policy, steps=3000, eval_every=500)),
    # stage III 5000 steps: 5 demonstrations per specification (~15,000 move_pill_bottle frames) seen as often as
    # 3 per specification at 3000 steps. With obs_stride 8 the oracle's dev success rose from 63.3 % (3 demos,
    # 3000 steps) to 80.0 % over two training seeds, paired +16.7 [+3.3, +30.0] (session 11, docs/results.md).
    "cpu_5demo": replace(_CPU, policy=replace(_CPU.policy, steps=5000, eval_every=500)),
    # the recipe of every table since session 15 (docs/results.md; results/session23/table.py gathers them), for
    # the 5-demo data of ``DEMO_STARTS``: stage II 600 steps (the text side's dev read-out 2.08 cm against 3.26 at
    # 150, session 12), stage III 5000 steps (``cpu_5demo``), the condition blurred by its nearest-neighbour
    # spacing (``cond_noise`` 1: ``fine``'s dev success +6.7 points, session 11, one seed; kept since) except where
    # the condition is the target itself in the box encoding (the oracle ``spec``, ``readout``, ``slots``), which is never
    # blurred. The state normaliser's floor is PolicyStageConfig's default. It is the files the tables were trained
    # with (results/reach_session21/fine600_all.yaml, results/readout_session22/pol_spec_floor.yaml):
    # tests/test_train_pipeline.py checks that. ~25 min of stage III per variant on one core here.
    "recipe": replace(_CPU, align=replace(_CPU.align, steps=600),
                      policy=replace(_CPU.policy, steps=5000, eval_every=500, cond_noise=1.0),
                      policy_by_variant={"spec": {"cond_noise": 0.0}, "readout": {"cond_noise": 0.0},
                                         "slots": {"cond_noise": 0.0}}),
    "paper": PipelineConfig(
        behavior=BehaviorTrainConfig(batch_size=128, steps=500 * 25, device="cuda"),
        align=AlignTrainConfig(batch_size=128, steps=375, device="cuda"),
        policy=PolicyStageConfig(preset="paper", batch_size=512, steps=300 * 8, device="cuda"),
    ),
}




class UnknownBudgetError(KeyError):
    """A budget name that is not in :data:`BUDGETS`."""


def get_budget(name: str) -> PipelineConfig:
    """The budget ``name`` (raises :class:`UnknownBudgetError` naming the known ones)."""
    try:
        return BUDGETS[name]
    except KeyError:
        raise UnknownBudgetError(f"unknown budget {name!r}; choose from {', '.join(BUDGETS)}") from None


__all__ = ["BUDGETS", "UnknownBudgetError", "get_budget"]
