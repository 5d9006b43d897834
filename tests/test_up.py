"""``t3dp up`` as a process per node: supervision (restart after kill -9), Ctrl-C, a node that fails to come up.

The graph tests run ``t3dp up`` as a subprocess (``python -m t3dp up``), as a person does, on the test run's ROS
domain (tests/conftest.py), with untrained ``none``-variant bundles (no language node: the quickest bring-up).
Children are found from the supervisor's ``started <node> (pid N, ...)`` lines.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from t3dp_core.paths import PARAMS_FILE, TWIN_CALIBRATION_FILE
from t3dp_nodes.bench.graph import make_untrained_bundle
from t3dp_nodes.graph import episode_from_status, file_params
from t3dp_nodes.supervisor import RestartBudget, describe_exit

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return make_untrained_bundle(tmp_path_factory.mktemp("bundle") / "none", task="reach", variant="none",
                                 down_dims=(16, 32))


@pytest.fixture(scope="module")
def robot_params(tmp_path_factory):
    """The shipped params file with perception's calibration set (no twin: perception refuses to guess it)."""
    doc = yaml.safe_load(PARAMS_FILE.read_text())
    doc["/**/perception"]["ros__parameters"]["calibration_file"] = str(TWIN_CALIBRATION_FILE)
    path = tmp_path_factory.mktemp("params") / "params.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


class Up:
    """``t3dp up ARGS`` as a subprocess; its stdout lines are collected as they come."""

    def __init__(self, args: list[str], tmp: Path) -> None:
        self.log_dir = tmp / "logs"
        self.err_path = tmp / "up.stderr"
        self.err = open(self.err_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "t3dp", "up", *args, "--log-dir", str(self.log_dir)],
                                     cwd=REPO, stdout=subprocess.PIPE, stderr=self.err, text=True,
                                     env={**os.environ, "OMP_NUM_THREADS": "1"})
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_line(self, contains: str, *, timeout: float = 120.0) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hit = next((line for line in list(self.lines) if contains in line), None)
            if hit is not None:
                return hit
            if self.proc.poll() is not None:
                self._reader.join(timeout=2.0)
                hit = next((line for line in self.lines if contains in line), None)
                if hit is not None:
                    return hit
                break
            time.sleep(0.05)
        raise AssertionError(f"no line containing {contains!r} (rc {self.proc.poll()}):\n" + "\n".join(self.lines)
                             + "\n--- stderr:\n" + self.stderr()[-3000:])

    def wait_file_line(self, path: Path, contains: str, *, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if path.is_file() and contains in path.read_text():
                return
            time.sleep(0.1)
        raise AssertionError(f"{path} never had {contains!r}")

    def pids(self) -> dict[str, list[int]]:
        """node -> pids of its processes (started and restarted)."""
        out: dict[str, list[int]] = {}
        for line in list(self.lines):
            if line.startswith(("started ", "restarted ")) and "(pid " in line:
                node = line.split()[1]
                out.setdefault(node, []).append(int(line.split("(pid ", 1)[1].split(",", 1)[0]))
        return out

    def finish(self, timeout: float = 60.0) -> int:
        code = self.proc.wait(timeout=timeout)
        self._reader.join(timeout=5.0)
        self.err.close()
        return code

    def stderr(self) -> str:
        if not self.err.closed:
            self.err.flush()
        return self.err_path.read_text()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def assert_no_child_alive(pids: dict[str, list[int]]) -> None:
    end = time.monotonic() + 5.0
    left = []
    while time.monotonic() < end:
        left = [(node, pid) for node, ps in pids.items() for pid in ps if alive(pid)]
        if not left:
            return
        time.sleep(0.1)
    raise AssertionError(f"children still alive after t3dp up exited: {left}")


# ------------------------------------------------------------------------------------------------ units
def test_restart_budget_allows_n_deaths_per_window():
    budget = RestartBudget(max_restarts=3, window_s=60.0)
    assert [budget.record(t) for t in (0.0, 10.0, 20.0)] == [True, True, True]
    assert budget.record(30.0) is False  # the 4th death within 60 s
    later = RestartBudget(max_restarts=3, window_s=60.0)
    assert all(later.record(t) for t in (0.0, 30.0, 61.0, 92.0, 123.0))  # never more than 3 in any 60 s
    assert RestartBudget(max_restarts=0).record(0.0) is False
    assert describe_exit(-9) == "exit code -9 (SIGKILL)" and describe_exit(1) == "exit code 1"


def test_the_twins_episode_status_line_is_read_back():
    line = ("twin: info: episode 2/3 done: success, final error 0.0123 m (reach, target [0.3, 0.0, 0.06] m, "
            "8 s sim, 41 commands)")
    ep, last = episode_from_status(line)
    assert ep == {"index": 1, "success": True, "final_error_m": 0.0123, "spec": [0.3, 0.0, 0.06], "duration_s": 8.0,
                  "commands": 41, "complete": True} and last is False
    assert episode_from_status(line.replace("2/3", "3/3"))[1] is True
    assert episode_from_status(line.replace("2/3", "4"))[1] is False  # episodes 0: forever
    assert episode_from_status("twin: info: twin stopped") is None
    # the reset note after an episode that is not the last is part of the line
    assert episode_from_status(line + "; resetting the scene, sim time skips 2 s (the graph's stale-chunk holds that "
                               "follow are the reset's)")[0] == ep


def test_params_file_sections_are_merged_per_node(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"use_sim_time": True, "x": 1}},
                                    "/**/policy": {"ros__parameters": {"x": 2, "bundle": "b"}},
                                    "/**/bridge": {"ros__parameters": {"x": 3}}}))
    assert file_params(path, "policy") == {"use_sim_time": True, "x": 2, "bundle": "b"}
    assert file_params(path, "twin") == {"use_sim_time": True, "x": 1}
    assert file_params(PARAMS_FILE, "bridge")["control_rate_hz"] == 10.0


def test_params_files_layer_in_order_and_the_demo_overlay_changes_only_the_twins_clock(tmp_path):
    """``t3dp up --config A --config B`` (and GraphOptions.config as a sequence): B's values win, A's others stay,
    as ros2 launch layers parameter files; every child gets the files in that order, its own overrides last.
    ``t3dp demo`` is the shipped params file with config/demo.yaml over it, and that overlay changes one value."""
    from t3dp_core.paths import DEMO_PARAMS_OVERLAY
    from t3dp_nodes.graph import params_files
    from t3dp_nodes.supervisor import NODE_MODULES, NodeProcess, Supervisor

    base, over = tmp_path / "a.yaml", tmp_path / "b.yaml"
    base.write_text(yaml.safe_dump({"/**/policy": {"ros__parameters": {"x": 1, "y": 1}}}))
    over.write_text(yaml.safe_dump({"/**/policy": {"ros__parameters": {"y": 2}}}))
    assert file_params((base, over), "policy") == {"x": 1, "y": 2} and file_params((over, base), "policy")["y"] == 1
    assert params_files(str(base)) == (base,) and params_files(None) == ()
    shipped = {n: file_params(PARAMS_FILE, n) for n in NODE_MODULES}
    demo = {n: file_params((PARAMS_FILE, DEMO_PARAMS_OVERLAY), n) for n in NODE_MODULES}
    changed = {(n, k) for n in NODE_MODULES for k, v in demo[n].items() if shipped[n].get(k) != v}
    assert changed == {("twin", "real_time_factor")} and demo["twin"]["real_time_factor"] == 0.5
    sup = Supervisor(tmp_path / "logs", params_files=(PARAMS_FILE, DEMO_PARAMS_OVERLAY), echo=False)
    cmd = sup.command(NodeProcess(name="twin", params={}, log_path=tmp_path / "t.log", params_path=tmp_path / "t.yaml"))
    files = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--params-file"]
    assert files == [str(PARAMS_FILE), str(DEMO_PARAMS_OVERLAY), str(tmp_path / "t.yaml")]


def test_the_demo_runs_the_shipped_bundle_in_the_template_then_in_a_wording_it_never_saw(tmp_path, monkeypatch):
    """``t3dp demo``'s closed loop: each episode the shipped params with the demo overlay; the twin is given the
    episode's start and specification; the shipped ``slots`` bundle gets the first instruction in the template and
    the second in an untrained phrasing (what the language node takes from it, and the template-only bundles do not)."""
    import numpy as np

    import t3dp_nodes.graph as graph_mod
    from t3dp.cli.demo import _closed_loop
    from t3dp_core.paths import DEMO_PARAMS_OVERLAY, SHIPPED_BUNDLE
    from t3dp_core.tasks import get_task
    from t3dp_nodes.graph import params_files
    from t3dp_sim.demos import split_jobs

    seen = []

    class Result:
        def summary_lines(self, first_episode):
            return []

        def to_dict(self):
            return {"episodes": []}

    monkeypatch.setattr(graph_mod, "run_graph", lambda options, log: seen.append(options) or Result())
    (tmp_path / "demo").mkdir()
    _closed_loop(tmp_path / "demo", SHIPPED_BUNDLE, episodes=2)
    assert len(seen) == 2 and all(params_files(o.config) == (PARAMS_FILE, DEMO_PARAMS_OVERLAY) for o in seen)
    # the twin gets the episode's start and, as its target, the specification (it judges by the numbers)
    assert all(set(o.overrides) == {"twin"} and set(o.overrides["twin"]) == {"start"} for o in seen)
    # the shipped bundle (slots) reads any wording: the first episode in the template, the second in another one
    task, jobs = get_task("move_pill_bottle"), split_jobs("move_pill_bottle", "heldout")[:2]
    assert [o.instruction for o in seen] == [task.format_instruction(jobs[0].spec),
                                             task.format_instruction(jobs[1].spec, phrasing=task.phrasing_names[1])]
    for o, job in zip(seen, jobs):
        assert np.allclose([float(v) for v in o.target.split(",")], job.spec, atol=1e-6)
    # a bundle that reads the template only gets the template in every episode
    from t3dp_core.models.condition import TextConditioner

    monkeypatch.setattr(TextConditioner, "reads_wording", property(lambda self: False))
    seen.clear()
    _closed_loop(tmp_path / "demo", SHIPPED_BUNDLE, episodes=2)
    assert [o.instruction for o in seen] == [task.format_instruction(job.spec) for job in jobs]


# ------------------------------------------------------------------------------------------------ graph
@pytest.mark.slow
def test_ctrl_c_during_the_bring_up_leaves_no_child_alive(bundle, robot_params, tmp_path):
    up = Up(["--config", str(robot_params), "--bundle", str(bundle)], tmp_path)
    try:
        up.wait_line("started bridge (pid")  # every child started; the policy is still loading torch
        pids = up.pids()
        assert set(pids) == {"perception", "policy", "bridge"}
        up.proc.send_signal(signal.SIGINT)
        code = up.finish()
    finally:
        up.kill()
    assert code == 130, "\n".join(up.lines) + up.stderr()[-3000:]
    assert "t3dp: interrupted" in up.stderr()
    assert_no_child_alive(pids)


@pytest.mark.slow
def test_a_node_that_fails_to_configure_makes_up_exit_1_naming_it(bundle, robot_params, tmp_path, capsys):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(bundle, broken)
    weights = broken / "policy.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])  # bundle.json is fine: only the policy's configure sees it
    up = Up(["--config", str(robot_params), "--bundle", str(broken)], tmp_path)
    try:
        code = up.finish(timeout=120.0)
    finally:
        up.kill()
    err = up.stderr()
    assert code == 1, err[-3000:]
    assert "t3dp: error: policy failed to come up (exit code 1)" in err
    assert "policy.safetensors" in err.split("t3dp: error:", 1)[1]  # the last lines of its log name the cause
    assert_no_child_alive(up.pids())
    # a bundle path that does not exist is refused before any process starts, naming the node
    from t3dp.cli import main as cli

    assert cli(["up", "--bundle", str(tmp_path / "nope"), "--log-dir", str(tmp_path / "logs2")]) == 1
    assert "t3dp: error: policy: not a bundle folder" in capsys.readouterr().err
    assert not (tmp_path / "logs2").exists()


@pytest.mark.slow
def test_a_restarted_bridge_stays_disabled_on_the_robot(bundle, robot_params, tmp_path):
    """Without the twin, --enable-bridge enables the bridge once; after a kill -9 it comes back disabled."""
    up = Up(["--config", str(robot_params), "--bundle", str(bundle), "--enable-bridge", "--duration", "120"], tmp_path)
    try:
        up.wait_line("bridge enabled")
        os.kill(up.pids()["bridge"][0], signal.SIGKILL)
        assert "exit code -9 (SIGKILL)" in up.wait_line("bridge died", timeout=10.0)
        up.wait_line("bridge active again", timeout=60.0)
        assert "stays DISABLED" in up.wait_line("bridge restarted: it stays", timeout=5.0)
        up.wait_line("bridge back in the loop", timeout=10.0)
        pids = up.pids()
        up.proc.send_signal(signal.SIGINT)
        code = up.finish()
    finally:
        up.kill()
    assert code == 0, "\n".join(up.lines) + up.stderr()[-3000:]
    assert_no_child_alive(pids)
    assert next(line for line in up.lines if line.startswith("bridge: ")).startswith("bridge: disabled, ")
    bridge_log = (up.log_dir / "bridge.log").read_text().split("--- t3dp up: bridge restart 1", 1)[1]
    assert "enabled" not in bridge_log.replace("disabled", "")  # the new process was never enabled


def test_a_killed_policy_is_replaced_by_its_spare_then_restarted_cold_and_chunks_come_again(bundle, tmp_path):
    """kill -9 of the policy under --standby: its waiting spare (imports done, bundle loaded, in the DDS graph as a
    hidden node without endpoints) becomes the policy (the same pid) and chunks come again; killed again before the next spare is due,
    it is restarted cold (a new interpreter). Exit reports: none from a SIGKILLed process; Ctrl-C leaves no
    process behind, spares included."""
    delay = 20.0
    up = Up(["--twin", "reach", "--bundle", str(bundle), "--episodes", "0", "--duration", "150", "--standby",
             "--standby-delay", str(delay)], tmp_path)
    policy_log = up.log_dir / "policy.log"
    try:
        up.wait_line("bridge enabled (twin)")
        up.wait_file_line(policy_log, "first chunk published")
        spare = int(up.wait_line("standby policy (pid ", timeout=60.0).split("(pid ", 1)[1].split(")", 1)[0])
        first = up.pids()["policy"][0]
        assert spare != first and alive(spare)
        up.wait_file_line(policy_log, "standby ready")  # its bundle loaded and warmed up
        assert f"standby: in the graph as _t3dp_standby_policy_{spare}" in policy_log.read_text()
        os.kill(first, signal.SIGKILL)
        died = up.wait_line("policy died", timeout=10.0)
        assert "exit code -9 (SIGKILL)" in died and "restarting it" in died
        assert f"(pid {spare}, from standby" in up.wait_line("restarted policy", timeout=10.0)
        back = up.wait_line("policy back in the loop", timeout=60.0)
        assert "(first chunk)" in back
        os.kill(spare, signal.SIGKILL)  # the promoted one, before its own spare is due: a cold restart
        end = time.monotonic() + 90.0
        while sum("policy back in the loop" in line for line in up.lines) < 2 and time.monotonic() < end:
            time.sleep(0.1)
        cold = up.pids()["policy"][-1]
        assert cold not in (first, spare) and alive(cold)
        assert sum(line.startswith("restarted policy") and "from standby" not in line for line in up.lines) == 1
        time.sleep(2.0)  # chunks keep coming from the new process
        spares = [int(line.split("(pid ", 1)[1].split(")", 1)[0]) for line in up.lines if line.startswith("standby policy (pid ")]
        pids = {**up.pids(), "spares": spares}
        up.proc.send_signal(signal.SIGINT)
        code = up.finish()
    finally:
        up.kill()
    out = "\n".join(up.lines)
    assert code == 0, out + up.stderr()[-3000:]
    assert_no_child_alive(pids)
    report = json.loads((up.log_dir / "policy.2.json").read_text())  # the cold process's exit report
    assert report["pid"] == cold and report["policy"]["chunks"] >= 2, report
    assert not (up.log_dir / "policy.0.json").exists() and not (up.log_dir / "policy.1.json").exists()  # SIGKILLed
    restarts = [line for line in up.lines if line.startswith("restart: policy")]
    assert len(restarts) == 2 and restarts[0].endswith("from standby") and "back in the loop after" in restarts[0]
    assert "exit code -9" in restarts[1] and not restarts[1].endswith("from standby")
    assert "(interrupted)" in next(line for line in up.lines if line.startswith("bridge: enabled, "))
    print(back)


def test_a_spare_prepares_what_its_params_files_name_and_the_promoted_node_takes_it_once(tmp_path, monkeypatch):
    """The standby hooks read the node's section of each --params-file (later files win) and leave one prepared
    object for the node's own loader, which builds afresh after that (a second restart of a cold process)."""
    from t3dp_nodes import language_node, policy_node

    built: list[str] = []
    monkeypatch.setattr(language_node, "_build_embedder", lambda name: built.append(name) or object())
    first, second = tmp_path / "a.yaml", tmp_path / "b.yaml"
    first.write_text("/**/language:\n  ros__parameters:\n    text_encoder: minilm\n")
    second.write_text("/**/language:\n  ros__parameters:\n    text_encoder: /bundles/pill\n")
    language_node.standby(["--params-file", str(first), "--params-file", str(second)])
    assert built == ["/bundles/pill"]
    prepared = language_node._PRELOADED["/bundles/pill"]
    assert language_node.build_embedder("/bundles/pill") is prepared and built == ["/bundles/pill"]
    assert language_node.build_embedder("/bundles/pill") is not prepared and built == ["/bundles/pill"] * 2

    class FakeBundle:
        inference, warmed = "eager", 0

        def warm_up(self) -> float:
            self.warmed += 1
            return 0.0

    loads: list[Path] = []
    monkeypatch.setattr("t3dp_core.bundle.PolicyBundle.load", lambda path, text: loads.append(path) or FakeBundle())
    bundle_dir = tmp_path / "bundle"
    bundle_dir.mkdir()
    (bundle_dir / "policy.safetensors").write_bytes(b"weights")
    (tmp_path / "p.yaml").write_text(f"/**/policy:\n  ros__parameters:\n    bundle: {bundle_dir}\n    inference: traced\n")
    policy_node.standby(["--params-file", str(tmp_path / "p.yaml")])
    assert len(loads) == 1
    taken = policy_node.load_bundle(bundle_dir)
    assert taken.inference == "traced" and taken.warmed == 1 and len(loads) == 1
    assert policy_node.load_bundle(bundle_dir) is not taken and len(loads) == 2
    policy_node.standby(["--params-file", str(tmp_path / "p.yaml")])
    (bundle_dir / "policy.safetensors").write_bytes(b"retrained weights")  # the folder rewritten after the spare loaded it
    assert policy_node.load_bundle(bundle_dir).warmed == 0 and len(loads) == 4  # loaded afresh, not the spare's
    policy_node.standby(["--params-file", str(first)])  # no policy bundle named: nothing to prepare
    assert len(loads) == 4


def test_up_with_the_twin_and_no_bundle_runs_the_shipped_one_for_its_task_only(tmp_path):
    """``t3dp up --twin move_pill_bottle`` needs no --bundle: the shipped bundle was trained on that task; for another
    task, or where a bundle is named (--bundle, an override, the params file), nothing is chosen for the user."""
    from t3dp_core.paths import SHIPPED_BUNDLE
    from t3dp_nodes.graph import GraphOptions, _with_default_bundle

    said: list[str] = []
    got = _with_default_bundle(GraphOptions(twin="move_pill_bottle"), log=said.append)
    assert Path(got.bundle) == SHIPPED_BUNDLE and len(said) == 1 and "shipped" in said[0]
    for options in (GraphOptions(twin="reach"), GraphOptions(), GraphOptions(twin="move_pill_bottle", bundle="mine"),
                    GraphOptions(twin="move_pill_bottle", overrides={"policy": {"bundle": "mine"}})):
        assert _with_default_bundle(options, log=said.append) == options
    params = tmp_path / "params.yaml"
    params.write_text("/**/policy:\n  ros__parameters:\n    bundle: mine\n")
    options = GraphOptions(twin="move_pill_bottle", config=params)
    assert _with_default_bundle(options, log=said.append) == options and len(said) == 1


def test_the_twins_target_is_checked_before_bring_up_and_a_free_wording_needs_target(tmp_path, capsys):
    """``t3dp up --twin T --instruction TEXT``: the twin parses TEXT's target in the template or one of the task's
    phrasings; any other wording (which a ``slots`` bundle may take) needs ``--target``. A target the twin cannot
    use is a GraphError before any node starts, naming the fix."""
    from t3dp.cli import main as cli
    from t3dp_core.paths import SHIPPED_BUNDLE
    import numpy as np

    from t3dp_nodes.graph import GraphError, GraphOptions, _twin_overrides, _twin_target, run_graph

    free = "pill bottle over at x 20, y -6"
    for options, problem in ((GraphOptions(twin="move_pill_bottle", instruction=free), "give the target itself as a spec"),
                             (GraphOptions(twin="move_pill_bottle", instruction=free, target="0.9,0.0"), "outside"),
                             (GraphOptions(twin="move_pill_bottle", target="0.2"), "needs 2 values")):
        with pytest.raises(GraphError, match=problem):
            run_graph(replace(options, bundle=str(SHIPPED_BUNDLE), log_dir=tmp_path / "logs"), log=lambda s: None)
        assert not list((tmp_path / "logs").glob("*.log"))  # no node was started
    with pytest.raises(GraphError, match="needs a twin"):
        run_graph(GraphOptions(target="0.2,-0.06", bundle=str(SHIPPED_BUNDLE)), log=lambda s: None)
    # a bundle that reads the template only: an instruction in another wording is refused before bring-up too (its
    # language node would refuse it, and the arm would hold all episode); with one that reads any wording it is not
    reworded = "Put the pill bottle down at x 20 cm, y -6 cm."
    options = GraphOptions(twin="move_pill_bottle", instruction=reworded)
    with pytest.raises(GraphError, match="a 'readout' bundle reads the template only"):
        _twin_target(options, {"variant": "readout"}, with_language=True, log=print)
    np.testing.assert_allclose(_twin_target(options, {"variant": "slots"}, with_language=True, log=print), [0.2, -0.06])
    # an instruction beside a target for another place: judged against the target, with a warning
    said: list[str] = []
    got = _twin_target(replace(options, target="0.25,0.0"), {"variant": "slots"}, with_language=True, log=said.append)
    np.testing.assert_allclose(got, [0.25, 0.0])
    assert len(said) == 1 and "judged against the target" in said[0]
    over = _twin_overrides(GraphOptions(twin="move_pill_bottle", instruction=free, target="0.2,-0.06"))
    assert over["spec"] == "0.2,-0.06" and over["instruction"] == free
    assert "spec" not in _twin_overrides(GraphOptions(twin="move_pill_bottle", instruction=free))
    # the CLI says the same in one line, exit code 1; --target is what it takes instead
    assert cli(["up", "--twin", "move_pill_bottle", "--instruction", free, "--log-dir", str(tmp_path / "cli")]) == 1
    assert "give the target itself as a spec" in capsys.readouterr().err
    assert cli(["up", "--twin", "move_pill_bottle", "--instruction", free, "--target", "0.9,0", "--log-dir", str(tmp_path / "cli")]) == 1
    assert "outside the feasible range" in capsys.readouterr().err
