"""Task families: instruction round trips, template and feasibility errors, disjoint even 20/20 splits."""

from __future__ import annotations

import re

import numpy as np
import pytest

from t3dp_core.tasks import PHRASINGS, TASKS, TRAINED_PHRASING, InstructionError, get_task, plot_splits


@pytest.mark.parametrize("name", list(TASKS))
def test_splits_are_disjoint_feasible_and_cover_the_region_evenly(name):
    task = get_task(name)
    s = task.splits()
    assert s["train"].shape == (20, task.dim) and s["heldout"].shape == (20, task.dim)
    assert not ({tuple(x) for x in s["train"]} & {tuple(x) for x in s["heldout"]})
    assert all(task.feasible(x) for x in np.concatenate([s["train"], s["heldout"]]))
    span = np.subtract(task.spec_high, task.spec_low)
    # Same region: the means agree to within 10 % of the span and every held-out target has a training target near it.
    assert np.all(np.abs(s["train"].mean(0) - s["heldout"].mean(0)) < 0.1 * span)
    d = np.linalg.norm((s["heldout"][:, None] - s["train"][None]) / span, axis=-1).min(1)
    assert d.max() < 1.5 * 20 ** (-1 / task.dim)  # about the spacing of 20 evenly spread points
    np.testing.assert_array_equal(task.splits()["train"], s["train"])  # deterministic


@pytest.mark.parametrize("name", list(TASKS))
def test_dev_split_is_disjoint_feasible_and_as_far_from_training_as_held_out(name):
    task = get_task(name)
    s = task.splits()
    assert s["dev"].shape == (10, task.dim)
    sets = {k: {tuple(x) for x in v} for k, v in s.items()}
    assert len(sets["dev"]) == 10 and not (sets["dev"] & sets["train"]) and not (sets["dev"] & sets["heldout"])
    assert all(task.feasible(x) for x in s["dev"])
    nearest = {k: np.linalg.norm(s[k][:, None] - s["train"][None], axis=-1).min(1).mean() for k in ("dev", "heldout")}
    assert nearest["dev"] >= 0.8 * nearest["heldout"]  # dev is not an easier, nearer-to-training set


def test_adding_the_dev_split_left_train_and_heldout_as_the_recorded_results_used_them():
    import json
    from pathlib import Path

    results = json.loads((Path(__file__).parents[1] / "results" / "move_pill_bottle" / "results.json").read_text())
    recorded = [e["spec"] for e in results["variants"]["fine"]["heldout"]["per_spec"][0]]
    np.testing.assert_allclose(get_task("move_pill_bottle").splits()["heldout"], recorded)


@pytest.mark.parametrize("name", list(TASKS))
def test_coverage_sets_are_nested_spread_and_never_a_held_out_or_dev_target(name):
    """Coverage runs (paper Table 3): N training specifications with the same held-out set."""
    task = get_task(name)
    s = task.splits()
    train = {tuple(x) for x in s["train"]}
    others = {tuple(x) for k in ("heldout", "dev") for x in s[k]}
    ids10, c10 = task.coverage(10)
    ids20, c20 = task.coverage(20)
    ids40, c40 = task.coverage(40)
    np.testing.assert_array_equal(c10, s["train"][ids10])  # spec ids are indices in the training split
    assert {tuple(x) for x in c20} == train and sorted(ids20) == list(range(20))
    np.testing.assert_array_equal(c20[:10], c10)  # nested: coverage 10 is a prefix of coverage 20
    np.testing.assert_array_equal(c40[:20], s["train"])
    assert list(ids40) == list(range(40)) and len({tuple(x) for x in c40}) == 40
    assert not ({tuple(x) for x in c40} & others) and all(task.feasible(x) for x in c40)

    def nearest(train_specs: np.ndarray) -> float:  # held-out targets' mean distance to a training one [m]
        return float(np.linalg.norm(s["heldout"][:, None] - train_specs[None], axis=-1).min(1).mean())

    assert nearest(c40) < nearest(c20) <= nearest(c10)  # more coverage: held-out targets nearer a training one
    span = np.subtract(task.spec_high, task.spec_low)
    assert np.all(np.abs(c10.mean(0) - s["train"].mean(0)) < 0.15 * span)  # the 10 spread over the region
    for bad in (0, 41):
        with pytest.raises(ValueError, match="coverage must be 1 .. 40"):
            task.coverage(bad)


@pytest.mark.parametrize("name", list(TASKS))
def test_instruction_round_trip(name):
    task = get_task(name)
    for spec in task.splits()["heldout"]:
        np.testing.assert_allclose(task.parse_instruction(task.format_instruction(spec)), spec)


@pytest.mark.parametrize("name", list(TASKS))
def test_every_phrasing_states_the_same_numbers_and_only_the_template_is_accepted(name):
    """The untrained phrasings (``t3dp sim eval --phrasing``) carry every number of the specification in integer
    cm, each a distinct wording and each naming the task's subject; the parser, so the robot's language node, still
    refuses all but the template; another task's instruction does not name the subject."""
    other = next(t for t in TASKS.values() if t.subject != get_task(name).subject)
    with pytest.raises(InstructionError, match=f"does not name the {get_task(name).subject}"):
        get_task(name).check_subject(other.format_instruction(other.splits()["heldout"][0]))
    task = get_task(name)
    assert task.phrasing_names[0] == TRAINED_PHRASING and set(task.phrasing_names) <= set(PHRASINGS)
    spec = task.splits()["heldout"][3]
    cm = [str(int(round(v * 100))) for v in spec]
    texts = {p: task.format_instruction(spec, phrasing=p) for p in task.phrasing_names}
    assert texts[TRAINED_PHRASING] == task.format_instruction(spec) and len(set(texts.values())) == len(texts) == 4
    for phrasing, text in texts.items():
        assert all(f" {v}" in text for v in cm), (phrasing, text)
        task.check_subject(text)  # every wording names the task's subject (what a free-wording text side requires)
        if phrasing == TRAINED_PHRASING:
            np.testing.assert_allclose(task.parse_instruction(text), spec)
        else:
            with pytest.raises(InstructionError, match="does not follow the template"):
                task.parse_instruction(text)
    def axis_order(text: str) -> list[str]:
        return sorted(task.spec_names, key=lambda n: text.index(f"{n} {cm[task.spec_names.index(n)]}"))

    assert axis_order(texts["swapped"]) != axis_order(texts[TRAINED_PHRASING]) == list(task.spec_names)
    with pytest.raises(ValueError, match="unknown phrasing 'polite'; choose from template, reworded"):
        task.format_instruction(spec, phrasing="polite")


def test_instruction_errors_name_the_problem():
    task = get_task("move_pill_bottle")
    with pytest.raises(InstructionError, match="does not follow the template"):
        task.parse_instruction("put the bottle somewhere nice")
    with pytest.raises(InstructionError, match="x = 50 cm is outside the feasible range 20 .. 34 cm"):
        task.parse_instruction("Pick up the pill bottle and place it at x 50 cm, y 0 cm.")
    with pytest.raises(InstructionError, match="from the base axis"):
        task.parse_instruction("Pick up the pill bottle and place it at x 34 cm, y 16 cm.")
    with pytest.raises(InstructionError, match="empty"):
        task.parse_instruction("  ")
    with pytest.raises(KeyError, match="unknown task"):
        get_task("juggle")


def test_start_configurations_reproducible_and_near_nominal():
    task = get_task("move_stapler")
    a, b = task.start_configurations(20, seed=0), task.start_configurations(20, seed=0)
    np.testing.assert_array_equal(a, b)
    assert np.all(np.abs(a[:, :2] - task.nominal_start) <= task.start_jitter)
    assert np.all(np.abs(a[:, 2]) <= task.start_yaw_range) and a[:, 2].std() > 0


def test_split_plot(tmp_path):
    plot_splits(get_task("move_pill_bottle"), tmp_path / "targets.png")
    assert (tmp_path / "targets.png").stat().st_size > 5000


def test_an_episode_target_comes_from_the_spec_else_the_instruction_else_the_first_training_one():
    task = get_task("move_pill_bottle")
    np.testing.assert_allclose(task.resolve_target(spec=" 0.31, -0.04", instruction="ignored"), [0.31, -0.04])
    np.testing.assert_allclose(task.resolve_target(instruction=task.format_instruction([0.25, 0.1])), [0.25, 0.1])
    np.testing.assert_allclose(task.resolve_target(), task.splits()["train"][0])
    for spec, problem in (("0.3;0.1", "comma-separated"), ("0.3", "needs 2 values"), ("0.9,0.0", "outside")):
        with pytest.raises(InstructionError, match=problem):
            task.resolve_target(spec=spec)
    with pytest.raises(InstructionError, match="template or any of the task's phrasings.*give the target itself as a spec"):
        task.resolve_target(instruction="go somewhere")
    # the twin judges an episode in any of the task's phrasings (a slots bundle takes them), the node the template only
    for phrasing in task.phrasing_names:
        text = task.format_instruction([0.25, -0.05], phrasing=phrasing)
        np.testing.assert_allclose(task.resolve_target(instruction=text), [0.25, -0.05])
        if phrasing != TRAINED_PHRASING:
            with pytest.raises(InstructionError, match="does not follow the template, e"):
                task.parse_instruction(text)
    with pytest.raises(InstructionError, match="outside"):  # feasibility holds in every phrasing
        task.resolve_target(instruction=task.format_instruction([0.45, 0.0], phrasing="terse"))


def test_named_numbers_are_checked_as_the_template_parse_checks_them():
    """What a free-wording text side reads (word before, value, token after per numeral) must be the task's
    specification, in cm, and feasible; another task's object named beside this one is refused."""
    pill, reach = get_task("move_pill_bottle"), get_task("reach")
    pill.check_named_numbers([("y", -4.0, "cm"), ("x", 31.0, "cm")])  # any order
    pill.check_named_numbers([("x", 31.0, ","), ("y", -4.0, "")])  # no unit: the terse wording ("": its end)
    reach.check_named_numbers([("x", 30.0, "cm"), ("y", 0.0, "cm"), ("z", 5.0, "")])
    cases = [([("x", 31.0, "cm")], "named by 'x', not by 'x', 'y' once each"),
             ([("x", 31.0, "cm"), ("x", 25.0, "cm")], "named by 'x', 'x'"),
             ([("x", 25.0, "mm"), ("y", 5.0, "mm")], "x 25 is followed by 'mm': give the numbers in cm"),
             ([("x", 60.0, "cm"), ("y", -4.0, "cm")], "x = 60 cm is outside the feasible range 20 .. 34 cm"),
             ([("x", 34.0, "cm"), ("y", 16.0, "cm")], "37.6 cm from the base axis")]
    for named, why in cases:
        with pytest.raises(InstructionError, match=re.escape(why)):
            pill.check_named_numbers(named, instruction="it")
    with pytest.raises(InstructionError, match="names the pill bottle, another task's object"):
        get_task("move_stapler").check_subject("Pick up the pill bottle next to the stapler and place it at x 31 cm, y -4 cm.")
    with pytest.raises(InstructionError, match="names the stapler, another task's object"):
        reach.check_subject("Move the gripper to the stapler at x 30 cm, y 0 cm, z 5 cm.")
