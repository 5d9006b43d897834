"""The t3dp CLI surface and the package boundaries a user relies on."""

from __future__ import annotations

import dataclasses

import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import t3dp_core
from t3dp.cli import COMMAND_MODULES, build_parser
from t3dp.cli import main as cli

REPO = Path(__file__).resolve().parents[1]


def test_every_subcommand_has_help(capsys):
    parser = build_parser()
    for name in COMMAND_MODULES:
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([name, "--help"])
        assert exc.value.code == 0
    assert "bench" in capsys.readouterr().out


@pytest.mark.slow
def test_building_the_cli_imports_no_torch():
    """Every ``t3dp`` command builds the whole parser first: it must not pay torch's import (seconds)."""
    code = "import sys, t3dp.cli; t3dp.cli.build_parser(); print(sorted(m for m in ('torch', 'transformers', 'mujoco', 'rclpy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]", out


def test_t3dp_core_never_imports_rclpy():
    modules = [m.name for m in pkgutil.walk_packages(t3dp_core.__path__, "t3dp_core.")]
    code = "import sys, importlib\n" + "".join(f"importlib.import_module({m!r})\n" for m in modules) + "print('rclpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "False", out.stderr
    offenders = [p for p in (REPO / "t3dp_core").rglob("*.py") if "import rclpy" in p.read_text() or "from rclpy" in p.read_text()]
    assert offenders == []


@pytest.mark.slow
def test_bench_preprocess_prints_one_json_object():
    # In a subprocess: the benchmark pins its process to one core.
    out = subprocess.run([sys.executable, "-m", "t3dp", "bench", "preprocess", "--json", "--iters", "100"],
                         capture_output=True, text=True, check=True, cwd=REPO)
    result = json.loads(out.stdout)
    assert result["points_in"] == 640 * 480 and result["point_step"] == 20 and result["points_out"] == 512
    for key in ("p50_ms", "p99_ms", "baseline_p50_ms"):
        assert result[key] > 0
    assert result["points_out"] <= result["points_cropped"] <= result["points_in"]
    assert result["meets_target"] == (result["p99_ms"] <= result["target_p99_ms"])


def test_bench_rejects_too_few_iterations(capsys):
    assert cli(["bench", "preprocess", "--iters", "10"]) == 1
    assert "--iters must be >= 100" in capsys.readouterr().err


@pytest.mark.parametrize("target", ["policy", "train"])
def test_bench_unknown_preset_is_a_one_line_error(target, capsys):
    assert cli(["bench", target, "--preset", "gpu"]) == 1
    err = capsys.readouterr().err
    assert "unknown preset 'gpu'; choose from paper, cpu" in err and "Traceback" not in err


@pytest.mark.parametrize("argv, named", [
    (["sim", "eval", "--task", "nosuch"], "t3dp sim eval: argument --task: invalid choice: 'nosuch'"),
    (["train", "all", "--variant", "nosuch"], "t3dp train all: argument --variant: invalid choice: 'nosuch'"),
    (["nosuch"], "argument COMMAND: invalid choice: 'nosuch'"),
])
def test_an_unknown_name_among_the_choices_is_one_line_and_exit_1(argv, named, capsys):
    with pytest.raises(SystemExit) as exc:
        cli(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 1
    assert err.startswith("t3dp: error: ") and named in err and err.count("\n") == 1, err


def test_demo_never_empties_a_folder_it_did_not_create(tmp_path):
    from t3dp.cli import CommandError
    from t3dp.cli.demo import MARKER, _prepare_out

    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    with pytest.raises(CommandError, match="did not create"):
        _prepare_out(mine)
    assert (mine / "thesis.tex").read_text() == "years of work"
    out = tmp_path / "demo"
    _prepare_out(out)  # created: marked as the demo's
    (out / "old.rrd").write_text("x")
    _prepare_out(out)  # an earlier demo's folder is replaced
    assert sorted(p.name for p in out.iterdir()) == [MARKER]


def test_docs_graph_md_is_the_graph_defined_in_code():
    """docs/graph.md is generated from t3dp_core/graph.py: regenerate it (python -m t3dp_core.graph > docs/graph.md)."""
    from t3dp_core.graph import graph_markdown

    assert (REPO / "docs" / "graph.md").read_text() == graph_markdown()


def test_no_module_writes_a_graph_topic_name_itself():
    """Topic names live in t3dp_core/graph.py only; nodes, bag tools, benches and the CLI import them."""
    import re

    from t3dp_core.graph import TOPICS

    names = {t.name for t in TOPICS}
    offenders = []
    for path in sorted((REPO / "t3dp").rglob("*.py")) + sorted((REPO / "t3dp_nodes").rglob("*.py")) + \
            sorted((REPO / "t3dp_core").rglob("*.py")) + sorted((REPO / "t3dp_sim").rglob("*.py")):
        if path.name == "graph.py" and path.parent.name == "t3dp_core":
            continue
        for k, line in enumerate(path.read_text().splitlines(), 1):
            for literal in re.findall(r'"(/[a-z_/]+)"', line):
                if literal in names:
                    offenders.append(f"{path.relative_to(REPO)}:{k}: {literal}")
    assert not offenders, offenders


def test_nothing_the_product_relies_on_points_outside_the_repository():
    """README, docs, config and code never send a reader to ../shared (facts are carried into the repository)."""
    hits = []
    for path in [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md")), *sorted((REPO / "config").iterdir()),
                 *sorted(p for d in ("t3dp", "t3dp_core", "t3dp_nodes", "t3dp_sim", "ros2_ws") for p in (REPO / d).rglob("*.py"))]:
        if path.is_file() and "shared/" in path.read_text(errors="replace").replace("shared_memory", ""):
            text = path.read_text(errors="replace")
            if "../shared" in text or "shared/design" in text or "shared/ros2" in text or "shared/piper" in text:
                hits.append(str(path.relative_to(REPO)))
    assert not hits, hits


def test_train_all_refuses_steps_and_offers_the_budgets(tmp_path, capsys):
    """--steps is per stage: refused for train all with the way out; --budget takes the core's presets."""
    from t3dp.cli import build_parser, main
    from t3dp_core.training.budgets import BUDGETS, UnknownBudgetError, get_budget

    assert main(["train", "all", "--dataset", str(tmp_path / "d.zarr"), "--out", str(tmp_path / "r"), "--steps", "5"]) == 1
    assert "--steps is per stage" in capsys.readouterr().err
    args = build_parser().parse_args(["train", "all", "--dataset", "d", "--out", "o", "--budget", "cpu_long_stage3", "--resume"])
    assert args.budget == "cpu_long_stage3" and args.resume
    assert main(["train", "all", "--dataset", str(tmp_path / "d.zarr"), "--out", str(tmp_path / "r"), "--budget", "huge"]) == 1
    assert "unknown budget 'huge'; choose from cpu" in capsys.readouterr().err
    assert get_budget("cpu_long_stage3").policy.steps == 3000 and set(BUDGETS) >= {"cpu", "paper"}
    with pytest.raises(UnknownBudgetError, match="choose from cpu"):
        get_budget("huge")


def test_train_all_without_a_budget_trains_the_recipe_the_tables_were_made_with(monkeypatch, capsys):
    """No --budget and no --config: the ``recipe`` budget (not PipelineConfig's bare defaults)."""
    import t3dp_core.data
    import t3dp_core.training.pipeline as pipeline
    from t3dp.cli import main
    from t3dp_core.training.budgets import get_budget

    seen = {}

    def fake_train_all(*, config, variant, **_):
        seen["config"], seen["variant"] = config, variant
        stage = type("Stage", (), {"best": "a/best", "best_metric": 0.1})
        return {"bundle": "b", "align": stage, "policy": stage}

    monkeypatch.setattr(pipeline, "train_all", fake_train_all)
    monkeypatch.setattr(t3dp_core.data, "DemoDataset", lambda path: path)
    assert main(["train", "all", "--dataset", "d.zarr", "--out", "o", "--variant", "readout"]) == 0
    assert seen["config"] == get_budget("recipe") and seen["variant"] == "readout"
    assert main(["train", "all", "--dataset", "d.zarr", "--out", "o", "--budget", "cpu"]) == 0
    assert seen["config"] == get_budget("cpu")
    import t3dp_core.training.policy as policy  # one stage alone: its part of the recipe, the variant's options included

    class Result:
        def to_dict(self):
            return {}

    monkeypatch.setattr(policy, "train_policy", lambda *, config, **_: seen.update(stage=config) or Result())
    assert main(["train", "policy", "--dataset", "d.zarr", "--out", "o", "--variant", "spec", "--seed", "2"]) == 0
    assert seen["stage"] == dataclasses.replace(get_budget("recipe").policy_config("spec"), seed=2)
    assert seen["stage"].cond_noise == 0.0 and seen["stage"].steps == 5000
    capsys.readouterr()


def test_a_damaged_bundle_is_one_line_naming_the_file(tmp_path, capsys):
    """A truncated policy.safetensors, a garbage or incomplete bundle.json: one error line naming the file, exit 1."""
    import json
    import shutil

    from t3dp.cli import main
    from t3dp_nodes.bench.graph import make_untrained_bundle

    good = make_untrained_bundle(tmp_path / "good", task="reach", variant="none", down_dims=(16, 32))
    cases = {}
    for name in ("truncated", "garbage_json", "no_policy", "misspelled", "misspelled_policy"):
        shutil.copytree(good, tmp_path / name)
        cases[name] = tmp_path / name
    weights = cases["truncated"] / "policy.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    (cases["garbage_json"] / "bundle.json").write_text("{not json")
    meta = json.loads((cases["no_policy"] / "bundle.json").read_text())
    del meta["policy"]
    (cases["no_policy"] / "bundle.json").write_text(json.dumps(meta))
    meta = json.loads((good / "bundle.json").read_text())
    (cases["misspelled"] / "bundle.json").write_text(json.dumps({**meta, "extar": {}}))
    (cases["misspelled_policy"] / "bundle.json").write_text(json.dumps({**meta, "policy": {**meta["policy"], "horizn": 16}}))
    expect = {"truncated": "policy.safetensors: not a readable safetensors file", "garbage_json": "bundle.json: not valid JSON",
              "no_policy": "bundle.json: lacks policy",
              "misspelled": "bundle.json: unknown key 'extar' (did you mean 'extra'?)",
              "misspelled_policy": "bundle.json: policy: DP3Config: unknown key 'horizn' (did you mean 'horizon'?)"}
    for name, path in cases.items():
        assert main(["bundle", "info", str(path)]) == 1, name
        err = capsys.readouterr().err.strip()
        assert expect[name] in err and len(err.splitlines()) == 1, (name, err)


def test_shipped_files_are_where_the_one_path_table_says():
    """t3dp_core.paths is the one place that locates the shipped files (package data under t3dp_core/_data, whose
    folders link to the checkout's); each exists at its checkout path, and a missing one is a one-line error naming
    it and the fix. No module finds files relative to its own (``parents[``): tests/test_install.py checks a wheel."""
    from t3dp_core import paths

    assert set(paths.SHIPPED_PATHS.values()) == {paths.SHIPPED_BUNDLE, paths.TWIN_CALIBRATION_FILE, paths.FASTDDS_PROFILE,
                                                 paths.PARAMS_FILE, paths.DEMO_PARAMS_OVERLAY}
    assert paths.REPO_ROOT == REPO and paths.DATA_DIR == REPO / "t3dp_core" / "_data"
    for name, p in paths.SHIPPED_PATHS.items():
        assert paths.shipped(p) == p and p == REPO / name, name
        assert (paths.DATA_DIR / name).resolve() == p.resolve(), name
    assert (REPO / "ros2_ws/src/t3dp_ros/config/params.yaml").is_file() and not (REPO / "ros2_ws/src/t3dp_ros/config/params.yaml").is_symlink()
    assert paths.PARAMS_FILE.resolve() == REPO / "ros2_ws/src/t3dp_ros/config/params.yaml"  # one file, the ament package's
    with pytest.raises(paths.ShippedFileMissing, match="reinstall t3dp"):
        paths.shipped(paths.SHIPPED_BUNDLE.parent / "no_such_bundle")
    offenders = [str(p) for p in sorted(REPO.glob("t3dp*/**/*.py")) if "parents[" in p.read_text()]
    assert not offenders, offenders



def test_a_missing_ros_is_one_line_naming_both_ways_to_get_it():
    """On a robot without the [ros] extra and without a sourced apt ROS 2, t3dp up says what to do."""
    code = ("import sys; sys.modules['rclpy'] = None; from t3dp.cli import main; "
            "sys.exit(main(['up', '--twin', 'reach', '--duration', '1']))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert "ROS 2 is not importable (rclpy)" in out.stderr and "/opt/ros/jazzy/setup.bash" in out.stderr and "[ros]" in out.stderr
