"""``t3dp bench soak``: the figures' arithmetic (no graph) and a short soak of the twin graph (slow).

The short soak runs ``python -m t3dp bench soak`` as a person does, on the test run's ROS domain
(tests/conftest.py), with an untrained ``none``-variant bundle (no language node: the quickest bring-up) and
twin episodes of 5 s of sim time (so that several run back to back in the half minute).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from t3dp_core.paths import PARAMS_FILE
from t3dp_nodes.bench.soak import (
    SUPERVISOR,
    SimWallClock,
    StatusCounter,
    death_from_line,
    default_warmup_s,
    evaluate_targets,
    latency_windows,
    pid_from_line,
    process_growth,
    read_rss_kb,
    supervised_node,
    worst_growth,
)

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------------ units
def test_growth_is_measured_from_the_first_sample_after_the_warm_up_to_the_last():
    t = [0.0, 10.0, 20.0, 30.0, 40.0]
    got = process_growth(t, [100.0, 180.0, 200.0, 202.0, 210.0], [7, 7, 7, 7, 7], warmup_s=15.0)
    assert got["start_mb"] == 200.0 and got["start_t_s"] == 20.0 and got["end_mb"] == 210.0 and got["end_t_s"] == 40.0
    assert got["rss_growth_pct"] == 5.0 and got["peak_mb"] == 210.0 and got["pid"] == 7 and got["pids"] == [7]


def test_growth_of_a_restarted_node_is_its_last_process_s():
    t = [0.0, 10.0, 20.0, 30.0, 40.0]
    got = process_growth(t, [300.0, 310.0, None, 250.0, 260.0], [7, 7, None, 9, 9], warmup_s=5.0)
    assert got["pid"] == 9 and got["pids"] == [7, 9]
    assert got["start_mb"] == 250.0 and got["end_mb"] == 260.0 and got["rss_growth_pct"] == 4.0 and got["peak_mb"] == 260.0
    assert process_growth(t, [None] * 5, [None] * 5, warmup_s=5.0)["rss_growth_pct"] is None


def test_warm_up_is_a_minute_or_a_tenth_of_a_short_run():
    assert default_warmup_s(1800.0) == 60.0 and default_warmup_s(60.0) == 6.0


def test_the_worst_process_and_the_targets_follow_the_numbers():
    procs = {"policy": {"rss_growth_pct": 1.5}, "bridge": {"rss_growth_pct": 6.25}, "twin": {"rss_growth_pct": None}}
    assert worst_growth(procs) == ("bridge", 6.25)
    targets, passed = evaluate_targets(rss_growth_pct=6.25, errors=0, process_deaths=0, completed=True)
    assert not targets["rss_growth_pct"]["passed"] and targets["errors"]["passed"] and not passed
    targets, passed = evaluate_targets(rss_growth_pct=4.99, errors=0, process_deaths=0, completed=True)
    assert passed and targets["rss_growth_pct"]["value"] == 4.99
    assert not evaluate_targets(rss_growth_pct=1.0, errors=1, process_deaths=0, completed=True)[1]
    assert not evaluate_targets(rss_growth_pct=1.0, errors=0, process_deaths=1, completed=True)[1]
    assert not evaluate_targets(rss_growth_pct=1.0, errors=0, process_deaths=0, completed=False)[1]
    assert not evaluate_targets(rss_growth_pct=None, errors=0, process_deaths=0, completed=True)[1]


def test_latency_windows_split_the_run():
    chunks = [(1.0, 50.0), (5.0, 70.0), (12.0, 90.0), (25.0, 110.0), (25.5, 120.0), (-1.0, 999.0), (31.0, 999.0)]
    commands = [0.5, 1.0, 11.0, 29.0, 30.0, 31.0]
    w = latency_windows(chunks, commands, run_s=30.0, window_s=10.0)
    assert [(x["t0_s"], x["t1_s"], x["chunks"], x["commands"]) for x in w] == [
        (0.0, 10.0, 2, 2), (10.0, 20.0, 1, 1), (20.0, 30.0, 2, 2)]
    assert w[0]["p50_ms"] == 60.0 and w[1]["p99_ms"] == 90.0 and w[2]["max_ms"] == 120.0 and w[0]["commands_per_s"] == 0.2
    short = latency_windows([], [], run_s=25.0, window_s=10.0)
    assert [x["t1_s"] for x in short] == [10.0, 20.0, 25.0] and short[2]["p50_ms"] is None


def test_sim_time_maps_to_wall_time_between_clock_messages():
    c = SimWallClock()
    c.add(1_000, 50_000)
    c.add(3_000, 54_000)
    assert c.wall_ns(1_000) == 50_000 and c.wall_ns(2_000) == 52_000 and c.wall_ns(3_000) == 54_000
    assert c.wall_ns(999) is None and c.wall_ns(3_001) is None and c.latest_sim_ns == 3_000
    c.add(1_000, 90_000)  # a restarted twin: the time line begins again
    assert c.wall_ns(2_000) is None and c.wall_ns(1_000) == 90_000


def test_status_lines_are_counted_per_phase_node_and_level():
    s = StatusCounter()
    s.add("bridge: warn: no chunk for 1500 ms while enabled")
    s.set_phase("run")
    s.add("policy: info: embedding accepted")
    s.add("bridge: warn: chunk rejected: 523 ms old")
    s.add("bridge: warn: chunk rejected: 611 ms old (4 similar suppressed)", t_s=3.0)
    s.add("perception: error: cloud rejected: no z field")
    s.add("not a status line")
    s.set_phase("shutdown")
    s.add("bridge: error: policy node is gone (it left the graph: shut down or cleaned up)")
    got = s.summary()
    assert got["errors"] == 1 and got["warnings"] == 2
    assert got["by_node"] == {"bridge": {"error": 0, "warn": 2, "info": 0}, "perception": {"error": 1, "warn": 0, "info": 0},
                              "policy": {"error": 0, "warn": 0, "info": 1}}
    assert got["bringup"]["warnings"] == 1 and got["shutdown"]["errors"] == 1 and got["unparsed"] == 1
    assert got["suppressed"]["run"] == 4
    rejected = [e for e in got["examples"] if "chunk rejected" in e["line"]]
    assert len(rejected) == 1 and rejected[0]["count"] == 2 and rejected[0]["phase"] == "run"


def test_the_supervisors_lines_give_pids_and_deaths():
    assert pid_from_line("started policy (pid 4242, log /tmp/x/policy.log)") == ("policy", 4242)
    assert pid_from_line("restarted twin (pid 17, log /tmp/x/twin.log)") == ("twin", 17)
    assert pid_from_line("graph up: perception, policy active (3.0 s)") is None
    assert death_from_line("policy died (exit code -9 (SIGKILL)) after 12.3 s: restarting it (restart 1; ...)") == (
        "policy", "exit code -9 (SIGKILL)")
    assert death_from_line("bridge died (exit code 1) after 2.0 s: giving up (4 deaths within 60 s)") == ("bridge", "exit code 1")


def test_rss_and_the_node_of_a_process_come_from_proc():
    assert read_rss_kb(os.getpid()) > 10_000 and supervised_node(os.getpid()) is None
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)", "-m", "t3dp_nodes.supervisor", "policy"])
    try:
        end = time.monotonic() + 10.0
        while supervised_node(child.pid) is None and time.monotonic() < end:  # until the exec
            time.sleep(0.02)
        assert supervised_node(child.pid) == "policy" and read_rss_kb(child.pid) > 0
    finally:
        child.kill()
        child.wait()
    assert read_rss_kb(child.pid) is None and supervised_node(child.pid) is None


# ------------------------------------------------------------------------------------------------ graph
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_short_soak_reports_memory_commands_errors_and_latency(tmp_path):
    from t3dp_nodes.bench.graph import make_untrained_bundle

    bundle = make_untrained_bundle(tmp_path / "none", task="move_pill_bottle", variant="none", down_dims=(16, 32))
    doc = yaml.safe_load(PARAMS_FILE.read_text())
    doc["/**/twin"]["ros__parameters"]["episode_s"] = 5.0  # episodes back to back within the half minute
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(doc))
    minutes, sample_s, window_s = 0.5, 2.0, 10.0
    cmd = [sys.executable, "-m", "t3dp", "bench", "soak", "--minutes", str(minutes), "--json", "--bundle", str(bundle),
           "--sample-s", str(sample_s), "--window-s", str(window_s), "--config", str(params),
           "--log-dir", str(tmp_path / "logs")]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=200,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    wall = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr[-4000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    print(f"soak of {minutes} min took {wall:.1f} s; latency {r['latency']['p50_ms']} / {r['latency']['p99_ms']} ms")

    assert r["completed"] and r["stop_reason"] == "stopped" and r["error"] is None
    assert r["run_s"] >= 60 * minutes and r["warmup_s"] == default_warmup_s(60 * minutes)
    # one entry per node process (no language node for a none-variant bundle) and this process
    assert set(r["processes"]) == {"perception", "policy", "bridge", "twin", SUPERVISOR}
    samples = r["samples"]
    t_s = samples["t_s"]
    assert t_s == sorted(t_s) and t_s[0] < sample_s and t_s[-1] >= 60 * minutes
    assert len(t_s) >= math.floor(60 * minutes / sample_s)
    for name, p in r["processes"].items():
        rss, pids = samples["rss_mb"][name], samples["pid"][name]
        assert len(rss) == len(pids) == len(t_s)
        assert all(v is not None and 20.0 < v < 4096.0 for v in rss), (name, rss)  # MiB: an interpreter with rclpy
        assert pids[-1] == p["pid"] and p["pid"] > 0 and not p["restarted"]
        # the growth, recomputed from the samples
        start = next(i for i, t in enumerate(t_s) if t >= r["warmup_s"])
        assert p["start_mb"] == rss[start] and p["end_mb"] == rss[-1] and p["peak_mb"] == max(rss)
        assert p["rss_growth_pct"] == pytest.approx(round(100 * (rss[-1] - rss[start]) / rss[start], 2), abs=1e-9)
    assert len({p["pid"] for p in r["processes"].values()}) == len(r["processes"])  # a process each
    worst = max(r["processes"], key=lambda n: r["processes"][n]["rss_growth_pct"])
    assert r["rss_growth_worst_process"] == worst and r["rss_growth_pct"] == r["processes"][worst]["rss_growth_pct"]
    assert r["processes"]["policy"]["end_mb"] > r["processes"]["bridge"]["end_mb"]  # torch + the model

    # the arm was commanded, the policy planned, episodes ran back to back
    assert r["commands"]["count"] > 0 and r["commands"]["per_s"] == pytest.approx(r["commands"]["count"] / (60 * minutes), abs=0.01)
    assert r["episodes"]["completed"] >= 2
    lat = r["latency"]
    windows = lat["windows"]
    busy = [w for w in windows if w["chunks"]]
    assert lat["chunks"] > 0 and lat["max_ms"] == max(w["max_ms"] for w in busy)  # the run's worst is a window's worst
    assert min(w["p50_ms"] for w in busy) <= lat["p50_ms"] <= max(w["p50_ms"] for w in busy)
    assert len(windows) == math.ceil(60 * minutes / window_s)
    assert [w["t0_s"] for w in windows] == [k * window_s for k in range(len(windows))]
    assert windows[-1]["t1_s"] == 60 * minutes
    assert sum(w["chunks"] for w in windows) == lat["chunks"]
    assert sum(w["commands"] for w in windows) == r["commands"]["count"]
    assert any(w["chunks"] for w in windows[1:])  # chunks keep coming, not only at the start

    # status counts and the targets computed from the numbers
    st = r["status"]
    assert st["errors"] == sum(c["error"] for c in st["by_node"].values())
    assert st["warnings"] == sum(c["warn"] for c in st["by_node"].values())
    assert r["process_deaths"] == 0 and r["deaths"] == [] and r["restarts"] == []
    targets = r["targets"]
    assert targets["rss_growth_pct"]["value"] == r["rss_growth_pct"]
    assert targets["rss_growth_pct"]["passed"] == (r["rss_growth_pct"] < 5)
    assert targets["errors"]["value"] == st["errors"] and targets["errors"]["passed"] == (st["errors"] == 0)
    assert targets["process_deaths"]["passed"]
    assert r["passed"] == (r["completed"] and all(t["passed"] for t in targets.values()))
