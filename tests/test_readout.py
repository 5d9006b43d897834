"""The outcome read-out of the ``readout`` variant: a ridge fit recovers a linear map, the encoding spans the
training range, and it round-trips through safetensors."""

from __future__ import annotations

import numpy as np
import pytest

from t3dp_core.models.readout import MIN_RANGE_M, OUTCOME_TILE, OutcomeReadout


def test_the_readout_recovers_a_linear_map_encodes_the_training_range_and_round_trips() -> None:
    rng = np.random.default_rng(0)
    features = rng.normal(size=(40, 12))
    truth = rng.normal(scale=0.05, size=(3, 12))
    outcomes = features @ truth.T + np.array([0.27, 0.0, 0.06])
    outcomes[:, 2] = 0.06 + 1e-4 * rng.normal(size=40)  # a dimension the demonstrations barely vary
    readout, alpha = OutcomeReadout.fit(features, outcomes)
    unseen = rng.normal(size=(5, 12))
    np.testing.assert_allclose(readout.predict(unseen)[:, :2], (unseen @ truth.T)[:, :2] + [0.27, 0.0], atol=2e-3)
    assert alpha > 0 and readout.cond_dim == 3 * OUTCOME_TILE
    assert readout.high[2] - readout.low[2] == pytest.approx(MIN_RANGE_M)  # not blown up to [-1, 1]
    cond = np.stack([readout.condition(f) for f in features])
    assert cond.shape == (40, 3 * OUTCOME_TILE) and cond.dtype == np.float32
    assert -1.0 < cond[:, 0].min() < -0.7 and 0.7 < cond[:, 0].max() < 1.0  # the training range with its margin
    np.testing.assert_array_equal(cond[:, 0], cond[:, 3])  # tiled
    again = OutcomeReadout.from_state_dict(readout.state_dict())
    np.testing.assert_array_equal(again.condition(unseen[0]), readout.condition(unseen[0]))
    with pytest.raises(ValueError, match="lacks"):
        OutcomeReadout.from_state_dict({})
    with pytest.raises(ValueError, match=">= 3 matching rows"):
        OutcomeReadout.fit(features[:2], outcomes[:2])
    with pytest.raises(ValueError, match="high not above low"):
        OutcomeReadout(readout.weight, readout.bias, readout.high, readout.low)


@pytest.fixture(scope="module")
def fitted_on_template():
    """``readout`` and ``slots`` conditioners of frozen MiniLM, their read-outs fitted (as stage II fits them) on the
    template's move_pill_bottle training instructions, to the specifications [m]."""
    from t3dp_core.models.condition import build_conditioner
    from t3dp_core.tasks import get_task

    task = get_task("move_pill_bottle")
    train = task.splits()["train"]
    instructions = [task.format_instruction(s) for s in train]
    return task, {variant: build_conditioner(variant).fit_readout(instructions, train)[0] for variant in ("readout", "slots")}


def _read_cm(cond, task, specs, phrasing) -> float:
    from t3dp_core.models.readout import box_value

    read = np.stack([box_value(cond.embed(task.format_instruction(s, phrasing=phrasing)), cond.readout.low, cond.readout.high)
                     for s in specs])
    return float(np.linalg.norm(read - specs, axis=1).mean() * 100)


def test_slots_reads_every_wording_that_names_the_numbers_as_the_template_and_readout_does_not(fitted_on_template) -> None:
    """Fitted on template instructions only, ``slots`` reads the dev specifications within 0.1 cm in every phrasing
    (other words, the other order, no unit): each numeral is read with the word naming it. ``readout``'s pooled
    tokens read the same instructions centimetres off outside the template (why ``slots`` exists)."""
    task, conds = fitted_on_template
    dev = task.splits()["dev"]
    for phrasing in task.phrasing_names:
        assert _read_cm(conds["slots"], task, dev, phrasing) < 0.1, phrasing
    assert _read_cm(conds["readout"], task, dev, "template") < 0.5
    assert min(_read_cm(conds["readout"], task, dev, p) for p in task.phrasing_names[1:]) > 2.0


@pytest.mark.parametrize("instruction, named", [
    ("Place the pill bottle with x at 30 cm and y at 2 cm.", "'at', 'at'"),  # the words naming them are not x, y
    ("Place the pill bottle at x 30 cm.", "'x'"),  # one coordinate missing
    ("Place the pill bottle at x 30 cm, y 2 cm, x 25 cm.", "'x', 'y', 'x'"),  # one twice
])
def test_slots_refuses_an_instruction_whose_numbers_it_cannot_assign_naming_the_words(fitted_on_template, instruction, named) -> None:
    from t3dp_core.models.readout import UnreadInstructionError
    from t3dp_core.tasks import InstructionError

    _, conds = fitted_on_template
    with pytest.raises(UnreadInstructionError, match=f"named by {named}, but those of the training instructions by 'x', 'y'"):
        conds["slots"].embed(instruction)
    assert issubclass(UnreadInstructionError, InstructionError)  # what the evaluator and the nodes catch


def test_a_slots_text_side_round_trips_with_the_words_it_accepts(fitted_on_template, tmp_path) -> None:
    from t3dp_core.models.condition import TextConditioner
    from t3dp_core.models.readout import UnreadInstructionError

    task, conds = fitted_on_template
    conds["slots"].save(tmp_path / "text")
    again = TextConditioner.load(tmp_path / "text")
    assert again.variant.name == "slots" and again.fingerprint == conds["slots"].fingerprint
    instruction = task.format_instruction(task.splits()["heldout"][0], phrasing="swapped")
    np.testing.assert_array_equal(again.embed(instruction), conds["slots"].embed(instruction))
    with pytest.raises(UnreadInstructionError):
        again.embed("Place the pill bottle at x 30 cm.")


def test_a_slots_read_out_without_the_words_it_accepts_is_refused_fitted_or_loaded(fitted_on_template, tmp_path) -> None:
    """Without its context words a slots read-out would read numbers named by any word and refuse nothing: neither
    a read-out fitted without them nor a saved text side that lost them is taken."""
    from dataclasses import replace

    from safetensors.numpy import load_file, save_file

    from t3dp_core.models.condition import ConditionError, TextConditioner
    from t3dp_core.models.readout import CONTEXTS_KEY

    _, conds = fitted_on_template
    with pytest.raises(ConditionError, match="must keep the words that named"):
        conds["slots"].with_readout(replace(conds["slots"].readout, contexts=None))
    conds["slots"].save(tmp_path / "text")
    weights = next((tmp_path / "text").glob("*.safetensors"))
    save_file({k: v for k, v in load_file(weights).items() if k != CONTEXTS_KEY}, weights)
    with pytest.raises(ConditionError, match="must keep the words that named"):
        TextConditioner.load(tmp_path / "text")
