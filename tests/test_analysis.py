"""Specification-geometry metrics and the same-state action probe on cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from t3dp_core.analysis.geometry import knn_preservation, specification_geometry
from t3dp_core.analysis.probe import same_state_probe

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_geometry_of_a_faithful_and_of_a_scrambled_embedding(rng):
    specs = rng.uniform(0, 1, (20, 2))
    faithful = np.concatenate([specs, np.ones((20, 1))], axis=1) * 10  # cosine distance follows position
    W, b = rng.normal(0, 3, (2, 500)), rng.uniform(0, 2 * np.pi, 500)
    perfect = specification_geometry(specs, np.cos(specs @ W + b))  # random Fourier features: cosine ~ RBF kernel
    assert perfect["knn@3"] > 0.6 and perfect["spearman"] > 0.5
    scrambled = specification_geometry(specs, rng.normal(size=(20, 16)))
    assert abs(scrambled["spearman"]) < 0.3 and scrambled["knn@3"] < 0.4
    assert specification_geometry(specs, faithful)["spearman"] > scrambled["spearman"]


def test_knn_hand_computed():
    specs = np.array([[0.0], [1.0], [2.0], [10.0], [11.0]])
    # Embeddings on a circle in the same order: cosine neighbours = spec neighbours for k=1.
    ang = np.array([0.0, 0.1, 0.2, 1.0, 1.1])
    emb = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    assert knn_preservation(specs, emb, k=1) == 1.0
    with pytest.raises(ValueError, match="more than 3"):
        knn_preservation(specs[:3], emb[:3], k=3)


@pytest.mark.slow
def test_probe_state_only_collapses_and_an_informative_condition_helps(rng):
    S, K = 4, 12
    spec = rng.uniform(-1, 1, (K, 2))
    states = np.repeat(rng.normal(size=(S, 1, 7)), K, axis=1)  # same state for every spec of a source
    targets = np.concatenate([np.repeat(spec[None], S, axis=0), np.zeros((S, K, 5))], axis=2) + states * 0.1
    res = same_state_probe(states, targets, {"state_only": None, "informative": spec, "noise": rng.normal(size=(K, 2))}, steps=600)
    assert res["informative"]["mae"] < 0.75 * res["state_only"]["mae"]
    assert res["noise"]["mae"] > res["informative"]["mae"]


@pytest.mark.slow
def test_probe_on_unseen_specifications_rewards_a_smooth_condition(rng):
    S, K = 4, 16
    spec = rng.uniform(-1, 1, (K, 2))
    states = np.repeat(rng.normal(size=(S, 1, 7)), K, axis=1)
    targets = np.concatenate([np.repeat(spec[None], S, axis=0), np.zeros((S, K, 1))], axis=2)
    res = same_state_probe(states, targets, {"state_only": None, "smooth": spec, "lookup": rng.normal(size=(K, 8))}, steps=200, spec_folds=4)
    assert res["smooth"]["folds"] == S * 4
    assert res["smooth"]["mae"] < 0.7 * res["lookup"]["mae"]  # a lookup-table condition cannot generalise to new specs
    assert res["smooth"]["mae"] < 0.7 * res["state_only"]["mae"]


def _episodes(successes: dict[int, list[bool]]) -> list[dict]:
    return [{"spec_id": k, "success": w} for k, ws in successes.items() for w in ws]


def test_success_interval_resamples_specifications_and_covers_the_rate():
    from t3dp_core.analysis.stats import success_interval

    eps = _episodes({k: [k % 2 == 0, k % 3 == 0, True] for k in range(20)})
    r = success_interval(eps)
    assert r["specs"] == 20 and r["episodes"] == 60
    assert r["low"] < r["rate"] < r["high"] and r["high"] - r["low"] < 0.4
    # the same per-specification rates over 5x the specifications: a narrower interval
    wide = success_interval(_episodes({k: [k % 2 == 0, k % 3 == 0, True] for k in range(100)}))
    assert wide["high"] - wide["low"] < r["high"] - r["low"]
    assert success_interval(_episodes({0: [True], 1: [True]})) == {"rate": 1.0, "low": 1.0, "high": 1.0, "specs": 2, "episodes": 2}


def test_paired_difference_pairs_by_specification():
    from t3dp_core.analysis.stats import paired_difference

    hard_easy = {k: [k < 10] * 3 for k in range(20)}  # half the specifications hard for both
    better = {k: [k < 10 or k % 2 == 0] * 3 for k in range(20)}  # a wins 5 of the hard ones, loses none
    d = paired_difference(_episodes(better), _episodes(hard_easy))
    assert d["diff"] == pytest.approx(0.25) and d["significant"] and d["low"] > 0
    same = paired_difference(_episodes(hard_easy), _episodes(hard_easy))
    assert same["diff"] == 0 and not same["significant"]
    with pytest.raises(ValueError, match="different specifications"):
        paired_difference(_episodes({0: [True]}), _episodes({1: [True]}))


def test_readout_error_rewards_a_smooth_condition_and_punishes_a_lookup(rng):
    from t3dp_core.analysis.geometry import specification_geometry

    train, held = rng.uniform(0.2, 0.34, (20, 2)), rng.uniform(0.2, 0.34, (20, 2))
    lift = rng.normal(size=(2, 16))
    smooth = specification_geometry(held, held @ lift, train_specs=train, train_embeddings=train @ lift)
    assert smooth["readout_cm"] < 0.01  # linear in the target: read back exactly
    fourier = lambda s: np.concatenate([np.sin(60 * s @ lift), np.cos(60 * s @ lift)], axis=1)  # noqa: E731
    lookup = specification_geometry(held, fourier(held), train_specs=train, train_embeddings=fourier(train))
    assert lookup["readout_cm"] > 2.0  # exact but not smooth: no interpolation between training targets
    assert "readout_cm" not in specification_geometry(held, held @ lift)


def _report(successes: dict[tuple[int, int], bool], *, split: str = "dev") -> dict:
    per_spec = [{"spec_id": i, "repeat": r, "success": ok, "outcome": "success" if ok else "toppled"}
                for (i, r), ok in sorted(successes.items())]
    return {"task": "move_pill_bottle", "split": split, "starts": 2, "episodes": len(per_spec), "per_spec": per_spec,
            "outcomes": {"success": sum(successes.values()), "toppled": sum(not v for v in successes.values())}}


def test_sim_compare_reads_reports_and_pairs_them_per_specification(tmp_path, capsys):
    import json

    from t3dp.cli import main as cli

    base = {(i, r): i < 3 for i in range(6) for r in range(2)}  # specifications 0-2 succeed: 50 %
    better = {**base, (3, 0): True, (3, 1): True, (4, 0): True, (4, 1): True}  # + specifications 3 and 4
    paths = []
    for name, rep in (("a", _report(base)), ("b", _report(better))):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(rep))
    assert cli(["sim", "compare", *map(str, paths), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["success"]["rate"] for r in out["reports"]] == [0.5, pytest.approx(10 / 12)]
    d = out["differences"][0]
    assert d["diff"] == pytest.approx(2 / 6) and d["specs"] == 6 and d["low"] >= 0.0
    (tmp_path / "held.json").write_text(json.dumps(_report(base, split="heldout")))
    assert cli(["sim", "compare", str(paths[0]), str(tmp_path / "held.json")]) == 1  # another split: not paired
    assert "not paired" in capsys.readouterr().err
    (tmp_path / "junk.json").write_text("{}")
    assert cli(["sim", "compare", str(tmp_path / "junk.json")]) == 1
    assert "not a t3dp sim eval --json report" in capsys.readouterr().err


def test_bundle_geometry_reads_a_text_side_on_a_split_and_refuses_what_it_cannot_embed(tmp_path, capsys):
    """``t3dp bundle geometry``: the oracle's text side (the parsed numbers, linear in the target) reads the dev
    targets back almost exactly; a folder without a text side or a task is a one-line error with exit 1."""
    import json

    from t3dp.cli import main as cli
    from t3dp_core.models.condition import build_conditioner

    build_conditioner("spec", task="move_pill_bottle").save(tmp_path / "text")
    assert cli(["bundle", "geometry", str(tmp_path / "text"), "--task", "move_pill_bottle", "--split", "dev", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["variant"] == "spec" and report["split"] == "dev" and report["specifications"] == 10
    assert report["readout_cm"] < 0.1 and report["spearman"] > 0.5  # cosine distances of a linear code: ordered, not equal
    assert cli(["bundle", "geometry", str(tmp_path / "text"), "--task", "move_pill_bottle", "--phrasing", "swapped"]) == 1
    assert "does not follow the template" in capsys.readouterr().err  # the oracle's parser reads the template only
    assert cli(["bundle", "geometry", str(tmp_path / "text")]) == 1  # no bundle.json: the task must be named
    assert "--task" in capsys.readouterr().err
    assert cli(["bundle", "geometry", str(tmp_path), "--task", "move_pill_bottle"]) == 1
    assert "text.json" in capsys.readouterr().err


def test_the_read_out_of_an_untrained_phrasing_is_the_one_fitted_on_the_template():
    """``condition_geometry(..., phrasing=P)``: the read-out is fitted on the training instructions as demonstrated
    (the template) and scored on the split in P, so a text side that reads the numbers by their position gets the
    held-out targets back in the template and misses them (x and y exchanged) in the swapped wording."""
    import re

    from t3dp_core.analysis.geometry import condition_geometry

    def by_position(text: str) -> np.ndarray:
        return np.array([float(v) for v in re.findall(r"-?\d+", text)])

    same = condition_geometry(by_position, task="move_pill_bottle", split="heldout")
    swapped = condition_geometry(by_position, task="move_pill_bottle", split="heldout", phrasing="swapped")
    assert same["readout_cm"] < 0.01 and swapped["readout_cm"] > 3.0
    with pytest.raises(ValueError, match="unknown phrasing"):
        condition_geometry(by_position, task="reach", split="dev", phrasing="polite")


def test_seed_table_pools_the_seeds_each_split_has_and_pairs_only_common_seeds(tmp_path):
    """results/*/table.py: per-seed and pooled success per variant; a difference over the seeds both sides have."""
    import json

    from t3dp_core.analysis.tables import seed_table

    def write(stem: str, split: str, wins: list[bool]) -> None:
        per_spec = [{"spec_id": i // 2, "success": w} for i, w in enumerate(wins)]  # 2 starts per specification
        (tmp_path / f"{stem}_{split}.json").write_text(json.dumps({"per_spec": per_spec}))

    write("a0", "heldout", [True] * 8)
    write("a1", "heldout", [True, True, True, False] * 2)
    write("a1", "dev", [True, False])
    write("b0", "heldout", [False, False, True, True] * 2)
    runs = {"A": {0: tmp_path / "a0", 1: tmp_path / "a1"}, "B": {0: tmp_path / "b0"}}
    rows, data = seed_table(runs, [("A", "B")])
    a = data["variants"]["A"]
    assert a["heldout"]["per_seed"][0]["rate"] == 1.0 and a["heldout"]["per_seed"][1]["rate"] == 0.75
    assert a["heldout"]["pooled"]["rate"] == 0.875 and a["heldout"]["pooled"]["episodes"] == 16
    assert list(a["dev"]["per_seed"]) == [1] and data["variants"]["B"]["dev"]["pooled"] is None
    pair = data["pairs"]["A - B"]
    assert "dev" not in pair and pair["heldout"]["seeds"] == [0] and pair["heldout"]["diff"] == 0.5  # seed 0 only
    assert rows[2].startswith("| A | 0, 1 | s1 50.0 | 50.0 % [50.0, 50.0] | s0 100.0 / s1 75.0 | 87.5 %")
    assert rows[-1].startswith("| A - B | - | +50.0 [")


def test_episodes_split_by_their_distance_to_the_nearest_training_target():
    """Near (within the radius of a training target) vs far: how a policy that only retrieves is told apart."""
    from t3dp_core.analysis.tables import by_nearest_training_target

    train = np.array([[0.20, 0.00, 0.05], [0.30, 0.10, 0.05]])
    eps = [{"spec": [0.21, 0.00, 0.05], "success": True}, {"spec": [0.21, 0.00, 0.05], "success": False},
           {"spec": [0.30, 0.12, 0.05], "success": True},  # 2.0 cm from the second: near
           {"spec": [0.25, 0.05, 0.05], "success": False}]  # 7.1 cm from both: far
    out = by_nearest_training_target(eps, train, radius_m=0.025)
    assert out["near"] == {"episodes": 3, "specs": 2, "success": pytest.approx(2 / 3)}
    assert out["far"] == {"episodes": 1, "specs": 1, "success": 0.0}
    assert by_nearest_training_target(eps[:1], train, radius_m=0.025)["far"] == {"episodes": 0, "specs": 0, "success": None}
    with pytest.raises(ValueError, match="3 values, the training targets 2"):
        by_nearest_training_target(eps, train[:, :2], radius_m=0.025)
    with pytest.raises(ValueError, match="radius_m"):
        by_nearest_training_target(eps, train, radius_m=0.0)


def test_nearest_rows_tabulate_every_run_with_a_held_out_file(tmp_path):
    """The results tables' --nearest rows: one per run that has a held-out file, the task's threshold as the
    radius, "-" where a part has no episode."""
    import json

    from t3dp_core.analysis.tables import nearest_rows
    from t3dp_core.tasks import get_task

    train = get_task("reach").splits()["train"]
    near = {"spec": list(train[0]), "success": True}
    (tmp_path / "a_heldout.json").write_text(json.dumps({"per_spec": [near, dict(near, success=False)]}))
    rows = nearest_rows({"A": {0: tmp_path / "a", 1: tmp_path / "missing"}}, task="reach")
    assert rows == ["| held out | within 2.5 cm of a training target | farther |", "|---|---|---|",
                    "| A, seed 0 | 50.0 % of 2 | - |"]


def test_ranking_reads_the_pooled_point_estimates_along_the_order(tmp_path):
    """Issue 15's ranking check (none < raw < global < fine held out): a tie or a drop breaks it; a variant
    without that split's file leaves it undecided."""
    import json

    from t3dp_core.analysis.tables import ranking

    def write(stem: str, wins: list[bool]) -> None:
        per_spec = [{"spec_id": i, "success": w} for i, w in enumerate(wins)]
        (tmp_path / f"{stem}_heldout.json").write_text(json.dumps({"per_spec": per_spec}))

    write("n", [False] * 4)
    write("r", [True, False, False, False])
    write("g0", [True, True, False, False])
    write("g1", [True, True, True, True])  # pooled with g0: 75 %
    write("f", [True, True, True, False])
    runs = {"none": {0: tmp_path / "n"}, "raw": {0: tmp_path / "r"}, "global": {0: tmp_path / "g0", 1: tmp_path / "g1"},
            "fine": {0: tmp_path / "f"}, "spec": {0: tmp_path / "missing"}}
    out = ranking(runs, ["none", "raw", "global", "fine"])
    assert out["rates"] == {"none": 0.0, "raw": 0.25, "global": 0.75, "fine": 0.75}
    assert out["holds"] is False and out["broken_at"] == [("global", "fine")]
    assert out["line"] == "none 0.0 < raw 25.0 < global 75.0 = fine 75.0"
    assert ranking(runs, ["none", "raw", "fine"])["holds"] is True
    undecided = ranking(runs, ["raw", "spec"])
    assert undecided["holds"] is None and undecided["line"] == "raw 25.0 ? spec -"
    assert ranking(runs, ["spec", "fine", "raw"])["holds"] is False  # a measured drop decides it
    with pytest.raises(ValueError, match="order must name"):
        ranking(runs, ["none", "nope"])
