"""A dead upstream node is known within 1 s: DDS liveliness on ``/t3dp/alive/<node>`` (0.5 s lease), the bridge holds.

The ROS-free parts on explicit numbers (:class:`PeerWatch`, ``BridgeLogic.upstream_lost``, the standing condition of
the status summary); then the real thing: a node in a subprocess offers its liveliness with the nodes' own
:class:`AliveBeacon`, the bridge (or the policy) in this process watches it, the subprocess is SIGKILLed, and the
report's delay is measured against 1.0 s; the bridge must send nothing more although its chunk still had points,
and after a restart of the subprocess it says so once and moves again on the next chunk.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(REPO / "config" / "fastdds_shm.xml"))

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from t3dp_core import graph  # noqa: E402
from t3dp_core.deploy.bridge import BridgeConfig, BridgeLogic, HoldReason, make_chunk  # noqa: E402
from t3dp_nodes import qos  # noqa: E402
from t3dp_nodes.codecs import stamp_to_ns  # noqa: E402
from t3dp_nodes.status import Level, PeerWatch, StatusReporter, watch_list  # noqa: E402
from test_nodes import HOME, BridgeRig, Harness, configure_activate, ramp  # noqa: E402

pytestmark = pytest.mark.timeout(60)

MS = 1_000_000
#: What the tests promise: a dead node is reported within this long after the kill [s].
REPORT_WITHIN_S = 1.0

#: A node's liveliness and nothing else, in its own process: the beacon every t3dp node makes (t3dp_nodes.status).
STUB = """
import sys
import rclpy
from rclpy.executors import ExternalShutdownException
from t3dp_nodes.status import AliveBeacon

rclpy.init()
node = rclpy.create_node(sys.argv[1] + "_stub")
AliveBeacon(node, sys.argv[1])
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""


def start_stub(role: str) -> subprocess.Popen:
    """A process offering ``/t3dp/alive/<role>`` (the test environment: same ROS domain, same Fast DDS profile)."""
    return subprocess.Popen([sys.executable, "-c", STUB, role], cwd=REPO, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def kill(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> float:
    """Signal ``proc``; the monotonic time of the signal."""
    t = time.monotonic()
    proc.send_signal(sig)
    proc.wait(timeout=10.0)
    return t


def stamped(h: Harness, msg_type, topic: str, profile) -> list:
    """(monotonic time of receipt, message) of every message on ``topic``."""
    box: list = []
    h.node.create_subscription(msg_type, topic, lambda m: box.append((time.monotonic(), m)), profile)
    return box


def first(box: list, pred) -> tuple[float, object] | None:
    return next(((t, m) for t, m in box if pred(m)), None)


# ------------------------------------------------------------------------------------------------ ROS-free
def test_peer_watch_reports_a_node_gone_only_after_it_was_seen_and_back_once():
    watch = PeerWatch(("policy", "perception"), lease_ms=500.0)
    assert watch.on_liveliness("perception", alive_count=0) is None  # never seen: it may not run here
    assert watch.on_liveliness("policy", alive_count=1) is None  # seen alive: nothing to say yet
    gone = watch.on_liveliness("policy", alive_count=0, not_alive_count_change=1)
    assert not gone.alive and gone.reason == "policy node is gone (liveliness lost, 0.5 s lease)"
    assert watch.on_liveliness("policy", alive_count=0, not_alive_count_change=0) is None  # said once
    assert watch.lost == {"policy": gone.reason}
    back = watch.on_liveliness("policy", alive_count=1)
    assert back.alive and "back" in back.reason and watch.lost == {}
    assert watch.on_liveliness("policy", alive_count=2) is None  # a second publisher: still just alive
    left = watch.on_liveliness("policy", alive_count=0, not_alive_count_change=0)  # a clean shutdown
    assert "left the graph" in left.reason
    check = watch_list(("policy", "perception", "language"))
    assert check("policy, perception") == ("policy", "perception") and check("") == ()
    for bad in ("policy,viz", "policy,policy", ["policy"]):
        with pytest.raises(ValueError):
            check(bad)


def test_a_standing_error_stays_in_the_diagnostics_until_cleared():
    now = [0.0]
    rep = StatusReporter("bridge", publish=lambda line: None, log=lambda lvl, t: None, clock_s=lambda: now[0], period_s=1.0)
    rep.standing("peer:policy", Level.ERROR, "policy node is gone")
    rep.error("policy node is gone", key="peer:policy")
    now[0] = 100.0  # long after the report's window
    assert rep.summary() == (Level.ERROR, "policy node is gone")
    rep.clear("peer:policy")
    assert rep.summary() == (Level.INFO, "ok")


def test_bridge_logic_holds_while_an_upstream_node_is_gone_and_resumes_on_the_next_chunk():
    t0 = 10_000 * MS
    period = 100 * MS
    logic = BridgeLogic(BridgeConfig())
    logic.on_joint_state(HOME, t0)
    assert logic.set_enabled(True)[0]
    assert logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    assert logic.tick(t0 + period) is not None and logic.has_chunk  # 7 points still to go
    logic.upstream_lost("policy", "policy node is gone (liveliness lost, 0.5 s lease)")
    assert not logic.has_chunk and logic.lost_upstream == {"policy": "policy node is gone (liveliness lost, 0.5 s lease)"}
    for k in range(2, 6):
        now = t0 + k * period
        logic.on_joint_state(HOME, now)
        assert logic.tick(now) is None and logic.hold_reason is HoldReason.UPSTREAM_LOST
    assert not logic.on_chunk(make_chunk(ramp(), stamp_ns=t0 + 5 * period), t0 + 5 * period)  # dropped meanwhile
    logic.upstream_back("policy")
    now = t0 + 6 * period
    logic.on_joint_state(HOME, now)
    assert logic.tick(now) is None and logic.hold_reason is HoldReason.NO_CHUNK  # the old chunk does not come back
    assert logic.on_chunk(make_chunk(ramp(), stamp_ns=now), now) and logic.enabled
    assert logic.tick(now + period) is not None


def test_only_the_alive_topics_carry_a_lease():
    """A subscription with a finite lease does not match a publisher with the default (infinite) one: inputs tools
    publish and topics bags replay must not request one."""
    leased = {t.name for t in graph.TOPICS if (t.publish and t.publish.lease_ms) or any(q.lease_ms for q in t.subscribe)}
    assert leased == {graph.alive_topic(n) for n in graph.ALIVE_NODES}
    assert graph.ACTION_CHUNK not in leased and graph.ESTOP not in leased


def test_a_lease_watcher_never_matches_a_default_qos_publisher_but_echo_hears_the_beacon(ctx):
    """``ros2 topic pub /t3dp/alive/policy`` (or a bag replay: no lease offered) cannot fake a live policy; ``ros2
    topic echo`` (default QoS: no lease requested) still hears the beacon."""
    from t3dp_nodes.status import AliveBeacon

    h = Harness(ctx)
    try:
        topic = graph.alive_topic("language")
        watcher = h.node.create_subscription(String, topic, lambda m: None, qos.ALIVE)
        echo: list = h.subscribe(String, topic, qos.profile(graph.LATCHED))
        fake = h.node.create_publisher(String, topic, qos.LATCHED)  # no lease offered
        beacon = AliveBeacon(h.node, "language")
        h.spin_until(lambda: watcher.get_publisher_count() >= 1 and echo, what="the beacon matched and heard")
        assert watcher.get_publisher_count() == 1  # the beacon only: the default-lease publisher does not match
        assert fake.get_subscription_count() == 1  # only the lease-free subscriber
        assert "pid" in echo[0].data
        beacon.destroy()
    finally:
        h.close()


# ------------------------------------------------------------------------------------------------ bridge
def test_a_watched_node_in_the_same_process_stays_alive_and_its_clean_leave_is_said(ctx):
    """Nodes sharing a process (the graph tests, a composed bring-up) see each other alive for as long as they
    run (automatic liveliness would be lost after one lease there: Fast DDS 2.14), also on sim time with no
    ``/clock`` (the beacon asserts on the steady clock); a destroyed beacon is a clean leave."""
    import rclpy

    from t3dp_nodes.status import AliveBeacon

    rig = BridgeRig(ctx)
    sim = rclpy.create_node("policy_on_sim_time", context=ctx, parameter_overrides=[Parameter("use_sim_time", value=True)])
    rig.h.nodes.append(sim)
    rig.h.executor.add_node(sim)
    beacon = AliveBeacon(sim, "policy")
    try:
        rig.h.spin_until(lambda: "policy" in rig.node.peers.watch.seen, what="the bridge to see the policy")
        rig.h.spin_for(4 * graph.ALIVE_LEASE_MS / 1000)
        assert rig.node.peers.lost == {} and not [x for x in rig.h.status_of("bridge") if "gone" in x.reason]
        beacon.destroy()
        line = rig.h.wait_status("bridge", "policy node is gone", timeout=5.0)
        assert line.level is Level.ERROR and "left the graph" in line.reason
    finally:
        rig.close()


@pytest.mark.parametrize("role", ["policy", "perception"])
def test_bridge_reports_a_killed_upstream_node_within_1_s_holds_and_recovers(ctx, role):
    # n_execute 16: the chunk would run 1.6 s, far longer than the report may take
    rig = BridgeRig(ctx, n_execute=16, chunk_timeout_ms=3000.0, upstream_timeout_ms=3000.0)
    stub = start_stub(role)
    try:
        status = stamped(rig.h, String, graph.STATUS, qos.STATUS)
        diags = stamped(rig.h, DiagnosticArray, graph.DIAGNOSTICS, qos.SERIES)
        rig.h.spin_until(lambda: role in rig.node.peers.watch.seen, timeout=15.0, what=f"the bridge to see the {role} alive")
        assert rig.enable().success
        rig.chunk_pub.publish(rig.chunk(ramp(step=0.002)))
        rig.h.spin_until(lambda: len(rig.cmds) >= 2, what="the chunk's first commands")

        t_kill = kill(stub)
        gone = f"{role} node is gone (liveliness lost, 0.5 s lease)"
        said = lambda m: m.data.startswith(f"bridge: error: {gone}")  # noqa: E731
        shown = lambda m: any(s.name == "t3dp/bridge" and s.level == DiagnosticStatus.ERROR and gone in s.message  # noqa: E731
                              for s in m.status)
        rig.h.spin_until(lambda: first(status, said) and first(diags, shown), timeout=5.0, what="the report of the kill")
        (t_said, line), (t_shown, _) = first(status, said), first(diags, shown)
        print(f"\n{role} killed: status after {t_said - t_kill:.3f} s, /diagnostics after {t_shown - t_kill:.3f} s")
        assert t_said - t_kill <= REPORT_WITHIN_S and t_shown - t_kill <= REPORT_WITHIN_S
        assert "holding" in line.data and role in rig.node.logic.lost_upstream

        # the chunk had 16 points from its stamp on: wait until its last one would have been due, and then some
        held_from_ns = rig.h.node.get_clock().now().nanoseconds
        chunk_end = stamp_to_ns(rig.cmds[0].header.stamp) + 16 * 100 * MS
        rig.h.spin_until(lambda: rig.h.node.get_clock().now().nanoseconds > chunk_end + 200 * MS, timeout=5.0,
                         what="the end of the chunk")
        assert len(rig.cmds) < 16, "the chunk ran on"
        assert rig.node.logic.hold_reason is HoldReason.UPSTREAM_LOST
        late = [m for m in rig.cmds if stamp_to_ns(m.header.stamp) > held_from_ns]
        assert not late, f"{len(late)} commands after the {role} was reported gone"
        rig.chunk_pub.publish(rig.chunk(ramp(step=0.002) + (rig.q - HOME)))  # a chunk of nobody's pipeline: dropped
        rig.h.wait_status("bridge", "chunk ignored: holding while")
        n = len(rig.cmds)

        stub = start_stub(role)
        back = rig.h.wait_status("bridge", f"{role} node is back", timeout=15.0)
        assert back.level is Level.INFO and "resuming on its next chunk" in back.reason
        rig.h.spin_for(0.5)
        assert len(rig.cmds) == n  # back, but nothing moves before a fresh chunk
        # the policy is back: it sends a chunk every half second, as a live one would, until the bridge commands
        # again and its diagnostics say OK (the last 4 s of reports are in the summary: a loaded machine's stale
        # joint-state warning can hold it at WARN for a while, and a silent policy turns it WARN again after 3 s)
        i_diag, next_chunk = len(diags), [0.0]

        def resumed() -> bool:
            if time.monotonic() >= next_chunk[0]:
                rig.chunk_pub.publish(rig.chunk(ramp(step=0.002) + (rig.q - HOME)))
                next_chunk[0] = time.monotonic() + 0.5
            ok = any(s.name == "t3dp/bridge" and s.level == DiagnosticStatus.OK for _, m in diags[i_diag:] for s in m.status)
            return ok and len(rig.cmds) >= n + 3

        rig.h.spin_until(resumed, timeout=15.0, what="commands of the next chunks and diagnostics OK again")
        # each loss said once and each return once (a stub starved of CPU past its 0.5 s lease is a second loss)
        losses = sum(said(m) for _, m in status)
        assert losses >= 1 and sum(f"{role} node is back" in m.data for _, m in status) == losses
    finally:
        if stub.poll() is None:
            kill(stub)
        rig.close()


def test_bridge_says_when_a_node_leaves_cleanly_and_watches_only_what_it_is_told(ctx):
    """A policy stopped with Ctrl-C (its beacon destroyed) is gone too, said as such; ``watch_nodes`` empty: the
    bridge watches nothing (and keeps commanding)."""
    rig = BridgeRig(ctx)
    stub = start_stub("policy")
    try:
        rig.h.spin_until(lambda: "policy" in rig.node.peers.watch.seen, timeout=15.0, what="the bridge to see the policy")
        kill(stub, signal.SIGINT)
        line = rig.h.wait_status("bridge", "policy node is gone", timeout=5.0)
        assert line.level is Level.ERROR and "left the graph" in line.reason
    finally:
        if stub.poll() is None:
            kill(stub)
        rig.close()
    blind = BridgeRig(ctx, watch_nodes="")
    try:
        assert blind.node.peers is None and blind.node.get_parameter("watch_nodes").value == ""
        assert blind.enable().success
        blind.chunk_pub.publish(blind.chunk(ramp()))
        blind.h.spin_until(lambda: len(blind.cmds) >= 2, what="commands of an unwatched bridge")
    finally:
        blind.close()


# ------------------------------------------------------------------------------------------------ policy
@pytest.mark.slow
def test_policy_reports_a_killed_perception_within_1_s(ctx, tmp_path, torch_one_thread):
    from t3dp_nodes.bench.graph import make_untrained_bundle
    from t3dp_nodes.policy_node import PolicyNode

    bundle = make_untrained_bundle(tmp_path / "none", task="reach", variant="none", down_dims=(16, 32))
    policy = PolicyNode(context=ctx, parameter_overrides=[Parameter("bundle", value=str(bundle))])
    configure_activate(policy)
    h = Harness(ctx, policy)
    stub = start_stub("perception")
    try:
        status = stamped(h, String, graph.STATUS, qos.STATUS)
        h.spin_until(lambda: "perception" in policy.peers.watch.seen, timeout=15.0, what="the policy to see perception")
        t_kill = kill(stub)
        h.spin_until(lambda: first(status, lambda m: m.data.startswith("policy: error: perception node is gone")),
                     timeout=5.0, what="the policy's report")
        t_said, _ = first(status, lambda m: m.data.startswith("policy: error: perception node is gone"))
        print(f"\nperception killed: the policy said so after {t_said - t_kill:.3f} s")
        assert t_said - t_kill <= REPORT_WITHIN_S
        assert policy.status.summary()[0] is Level.ERROR
        stub = start_stub("perception")
        h.wait_status("policy", "perception node is back", timeout=15.0)
        assert policy.status.summary() == (Level.INFO, "ok") or "perception" not in policy.status.summary()[1]
    finally:
        if stub.poll() is None:
            kill(stub)
        h.close()


def test_the_shipped_profile_shortens_discovery_and_the_bench_measures_both_profiles(tmp_path):
    """A restarted node's first input waits on discovery: the shipped profile re-announces every 0.25 s (Fast DDS
    default 3 s); ``t3dp bench discovery`` times a joining process with it and with the defaults (its baseline)."""
    import xml.etree.ElementTree as ET

    from t3dp_core.paths import FASTDDS_PROFILE
    from t3dp_nodes.bench.discovery import baseline_profile, bench_discovery

    ns = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}

    def announcement(path: Path):
        return ET.parse(path).getroot().find(".//f:participant/f:rtps/f:builtin/f:discovery_config/f:leaseAnnouncement", ns)

    lease = announcement(FASTDDS_PROFILE)
    assert lease is not None and lease.find("f:sec", ns).text == "0" and lease.find("f:nanosec", ns).text == "250000000"
    base = baseline_profile(FASTDDS_PROFILE, tmp_path / "base.xml")
    assert announcement(base) is None and "<segment_size>67108864</segment_size>" in base.read_text()
    out = bench_discovery(tries=2)
    assert len(out["join_s"]) == len(out["baseline_join_s"]) == 2
    assert all(0.0 < s < 20.0 for s in out["join_s"] + out["baseline_join_s"]) and out["max_s"] == max(out["join_s"])
    with pytest.raises(ValueError, match="tries"):
        bench_discovery(tries=1)
