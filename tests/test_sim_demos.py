"""Twin demonstrations (t3dp_sim.demos, ``t3dp sim demos``): dataset + bags that rebuild the same dataset, and the
committed bags under bags/ replayed through the converter."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from t3dp.cli import main as cli
from t3dp_core.bags import bag_info, read_messages
from t3dp_core.bags.to_dataset import bags_to_dataset
from t3dp_core.bags.topics import CLOUD, EPISODE, INSTRUCTION, JOINT_COMMANDS, JOINT_STATES, REWARD, TOPICS
from t3dp_core.calibration.defaults import twin_calibration
from t3dp_core.data import DemoDataset, EpisodeMeta
from t3dp_core.kinematics.piper import tool_position
from t3dp_core.pointcloud import CloudPreprocessor
from t3dp_core.robot import JOINT_NAMES, POSITION_LOWER, POSITION_UPPER
from t3dp_core.tasks import get_task
from t3dp_sim.demos import DEPTH_PROFILES, EXTRA_TRAIN_START_SEED, STATE_LEAD_NS, DemoError, make_env, record_demos, record_episode, split_jobs
from t3dp_sim.env import TwinEnv
from t3dp_sim.experts import run_expert

REPO = Path(__file__).resolve().parents[1]
COMMITTED = sorted(p for p in (REPO / "bags").iterdir() if p.is_dir())


def _stamp(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _preprocessor() -> CloudPreprocessor:
    return CloudPreprocessor(calibration=twin_calibration())


@pytest.mark.slow
def test_demos_cli_writes_dataset_and_bags_that_rebuild_it(tmp_path, capsys):
    assert cli(["sim", "demos", "--task", "reach", "--split", "train", "--out", str(tmp_path), "--bags",
                "--episodes", "2", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and summary["expert_success_rate"] == 1.0 and summary["kept"] == 2
    assert summary["camera"] == "640x480"
    ds = DemoDataset(tmp_path / "reach_train.zarr")
    assert summary["dataset"] == str(tmp_path / "reach_train.zarr") and len(ds) == 2
    specs = get_task("reach").splits()["train"]
    for i, meta in enumerate(ds.episodes):
        assert (meta.spec_id, meta.split, meta.source, meta.task) == (i, "train", "twin", "reach")
        assert meta.spec == tuple(specs[i]) and meta.extra["success"] and not meta.extra["truncated"]
    bags = [tmp_path / "bags" / f"reach_train_{i:03d}" for i in range(2)]
    assert summary["bags"] == [str(b) for b in bags]
    rebuilt = bags_to_dataset(bags, tmp_path / "rebuilt.zarr", preprocessor=_preprocessor(), progress=False)
    assert len(rebuilt) == 2
    for a, b in zip(ds, rebuilt):
        assert len(a) == len(b)
        np.testing.assert_array_equal(a.point_cloud, b.point_cloud)  # bit-identical: same clouds, same seeds
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.reward, b.reward)
        np.testing.assert_allclose(a.timestamp, b.timestamp, atol=1e-12)
        assert a.meta == b.meta
    # stamps: state just before the cloud (frame 0 at t = 0 shares it), command and reward at the cloud's stamp
    clouds, states, commands, rewards = [], [], [], []
    for topic, t, msg in read_messages(bags[0], topics=(CLOUD, JOINT_STATES, JOINT_COMMANDS, REWARD)):
        {CLOUD: clouds, JOINT_STATES: states, JOINT_COMMANDS: commands, REWARD: rewards}[topic].append(
            t if topic == REWARD else _stamp(msg))
    period = 100_000_000
    assert clouds == [k * period for k in range(len(ds.episode(0)))]
    assert states == [max(c - STATE_LEAD_NS, 0) for c in clouds] and commands == clouds and rewards == clouds


@pytest.mark.slow
def test_record_episode_matches_run_expert_and_splits_pair_starts():
    job = split_jobs("reach", "train")[5]
    with TwinEnv("reach") as env:
        ref = run_expert(env, spec=job.spec, seed=5)
        rec, episode = record_episode(env, spec=job.spec, seed=5, spec_id=5)
    np.testing.assert_array_equal(rec.points, ref.points)
    np.testing.assert_array_equal(rec.action, ref.action)
    np.testing.assert_array_equal(rec.reward, ref.reward)
    np.testing.assert_array_equal(rec.cloud_stamp_ns, ref.cloud_stamp_ns)
    assert episode.meta.spec_id == 5 and episode.meta.source == "twin"
    pill = get_task("move_pill_bottle")
    for split, seed in (("train", 0), ("heldout", 1)):
        jobs = split_jobs("move_pill_bottle", split)
        assert len(jobs) == 20
        np.testing.assert_array_equal(np.stack([j.start for j in jobs]), pill.start_configurations(20, seed=seed))
        np.testing.assert_array_equal(np.stack([j.spec for j in jobs]), pill.splits()[split])
    assert all(j.start is None for j in split_jobs("reach", "heldout"))
    # powered evaluation: repeat 0 is the split's own start, the further repeats are other starts of the same spec
    jobs = split_jobs("move_pill_bottle", "heldout", starts=3)
    assert len(jobs) == 60 and [(j.spec_id, j.repeat) for j in jobs[:4]] == [(0, 0), (0, 1), (0, 2), (1, 0)]
    np.testing.assert_array_equal(np.stack([j.start for j in jobs if j.repeat == 0]), pill.start_configurations(20, seed=1))
    assert len({tuple(j.start) for j in jobs}) == 60 and all(np.array_equal(j.spec, jobs[3 * j.spec_id].spec) for j in jobs)
    assert len(split_jobs("move_pill_bottle", "dev")) == 10
    # coverage runs: the 20's jobs keep their spec ids and starts; the ones beyond draw new starts
    standard = {(j.spec_id, j.repeat): j for j in split_jobs("move_pill_bottle", "train", starts=2)}
    c10 = split_jobs("move_pill_bottle", "train", starts=2, coverage=10)
    assert len(c10) == 20 and len({j.spec_id for j in c10}) == 10
    for j in c10:
        ref = standard[(j.spec_id, j.repeat)]
        np.testing.assert_array_equal(j.spec, ref.spec)
        np.testing.assert_array_equal(j.start, ref.start)
    c40 = split_jobs("move_pill_bottle", "train", coverage=40)
    assert [j.spec_id for j in c40] == list(range(40))
    extra_starts = np.stack([j.start for j in c40[20:]])
    np.testing.assert_array_equal(extra_starts, pill.start_configurations(20, seed=EXTRA_TRAIN_START_SEED))
    with pytest.raises(DemoError, match="use it with split 'train'"):
        split_jobs("move_pill_bottle", "heldout", coverage=10)
    with pytest.raises(DemoError, match="coverage must be 1 .. 40"):
        split_jobs("move_pill_bottle", "train", coverage=41)
    with pytest.raises(DemoError, match="starts must be"):
        split_jobs("reach", "dev", starts=0)
    with pytest.raises(DemoError, match="split must be"):
        split_jobs("reach", "test")


def test_failed_episodes_are_dropped_unless_kept(tmp_path):
    kw = dict(split="train", episodes=1, profile="212x120", max_frames=1, progress=False)  # 3.6 cm from the target
    with pytest.raises(DemoError, match="no episode to keep"):
        record_demos("reach", out=tmp_path / "a", bags=True, **kw)
    assert not (tmp_path / "a" / "reach_heldout.zarr").exists() and not list((tmp_path / "a" / "bags").iterdir())
    r = record_demos("reach", out=tmp_path / "b", bags=True, keep_failed=True, **kw)
    assert r["expert_success_rate"] == 0.0 and r["kept"] == 1 and r["frames"] == 1 and len(r["failures"]) == 1
    meta = DemoDataset(r["dataset"]).episodes[0]
    assert meta.extra["truncated"] and meta.extra["camera"] == "212x120" and meta.split == "train"
    info = bag_info(r["bags"][0])
    assert info["topics"][CLOUD]["count"] == 1
    with pytest.raises(DemoError, match="exists"):
        record_demos("reach", out=tmp_path / "b", bags=True, keep_failed=True, **kw)
    with pytest.raises(DemoError, match="unknown depth profile"):
        make_env("reach", profile="1280x720")
    cov = record_demos("reach", out=tmp_path / "c", keep_failed=True, coverage=2, split="train", profile="212x120",
                       max_frames=1, progress=False)  # a coverage run's dataset: its own name, the coverage's spec ids
    ids, specs = get_task("reach").coverage(2)
    assert Path(cov["dataset"]).name == "reach_train_c2.zarr" and cov["coverage"] == 2
    got = DemoDataset(cov["dataset"]).episodes
    assert [m.spec_id for m in got] == list(ids) and np.allclose([m.spec for m in got], specs)
    with pytest.raises(DemoError, match="give one"):
        record_demos("reach", out=tmp_path / "d", coverage=2, **kw)


def test_depth_profiles_render_their_intrinsics():
    for name in ("424x240", "212x120"):
        intr = DEPTH_PROFILES[name]
        with make_env("reach", profile=name) as env:
            obs = env.reset(spec=get_task("reach").splits()["train"][0], seed=0)
            got = env.camera.intrinsics
            assert (got.width, got.height) == (intr.width, intr.height)
            np.testing.assert_allclose([got.fx, got.fy, got.cx, got.cy], [intr.fx, intr.fy, intr.cx, intr.cy], atol=1e-4)
            assert 0.5 * intr.width * intr.height < obs.cloud.num_points <= intr.width * intr.height
            assert obs.points.shape == (512, 3)


@pytest.mark.parametrize("bag", COMMITTED, ids=[p.name for p in COMMITTED])
def test_committed_bag_replays_through_the_converter(bag, tmp_path):
    info = bag_info(bag)
    assert {t: v["type"] for t, v in info["topics"].items()} == TOPICS
    n = info["topics"][CLOUD]["count"]
    assert n >= 10 and all(info["topics"][t]["count"] == n for t in (JOINT_STATES, JOINT_COMMANDS, REWARD))
    meta = None
    cloud_stamps, state_stamps = [], []
    for topic, _, msg in read_messages(bag):
        if topic == CLOUD:
            assert msg.header.frame_id == "camera_depth_optical_frame" and msg.height == 1 and not msg.is_bigendian
            assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
                ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("rgb", 16, 7, 1)]
            assert msg.point_step == 20 and msg.row_step == 20 * msg.width and len(msg.data) == msg.row_step
            assert 10_000 < msg.width <= 212 * 120  # the 212x120 profile (424x240 + decimation 2)
            cloud_stamps.append(_stamp(msg))
        elif topic in (JOINT_STATES, JOINT_COMMANDS):
            assert list(msg.name) == list(JOINT_NAMES) and msg.header.frame_id == ""
            q = np.asarray(msg.position)
            assert np.all(q >= POSITION_LOWER - 1e-3) and np.all(q <= POSITION_UPPER + 1e-3)  # [rad], gripper [m]
            if topic == JOINT_STATES:
                state_stamps.append(_stamp(msg))
        elif topic == EPISODE:
            meta = EpisodeMeta.from_dict(json.loads(msg.data))
        elif topic == INSTRUCTION:
            instruction = msg.data
    assert meta is not None and meta.source == "twin" and meta.instruction == instruction
    assert all(s <= c for s, c in zip(state_stamps, cloud_stamps))
    task = get_task(meta.task)
    np.testing.assert_allclose(task.parse_instruction(instruction), meta.spec)
    ds = bags_to_dataset([bag], tmp_path / "replay.zarr", preprocessor=_preprocessor(), progress=False)
    ep = ds.episode(0)
    assert len(ep) == n and ep.point_cloud.shape == (n, 512, 3) and ep.meta == meta
    assert np.all(twin_calibration().workspace.contains(ep.point_cloud.reshape(-1, 3)))
    np.testing.assert_allclose(np.diff(ep.timestamp), 0.1, atol=1e-9)
    assert 0.0 <= ep.state[:, 6].min() and ep.state[:, 6].max() <= 0.0701  # gripper opening [m]
    if meta.extra["success"]:  # the whole reach episode: the expert's last command puts the tool on the target
        assert meta.task == "reach" and not meta.extra["truncated"]
        err = np.linalg.norm(tool_position(ep.action[-1].astype(np.float64)).reshape(3) - np.asarray(meta.spec))
        assert err < task.success_threshold
    else:
        assert meta.extra["truncated"]


def test_committed_bags_fit_the_budget():
    assert {p.name for p in COMMITTED} == {"reach_train_000", "move_pill_bottle_train_000_first2s"}
    total = sum(f.stat().st_size for p in COMMITTED for f in p.rglob("*") if f.is_file())
    assert total <= 20e6, f"bags/ holds {total / 1e6:.1f} MB"


@pytest.mark.slow
def test_sim_targets_expert_and_bench_cli(tmp_path, capsys):
    assert cli(["sim", "targets", "--task", "reach", "--out", str(tmp_path / "t.png")]) == 0
    assert (tmp_path / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    assert cli(["sim", "expert", "--task", "reach", "--split", "heldout", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["episodes"] == 20 and r["seed"] == 1 and r["split"] == "heldout"
    assert r["success_rate"] == 1.0 - len(r["failures"]) / 20  # the rate counts the failures it lists
    assert cli(["bench", "sim", "--json", "--frames", "1", "--physics-steps", "10", "--task", "reach"]) == 0
    b = json.loads(capsys.readouterr().out)
    assert b["render_ms"]["p50"] > 0 and b["physics_steps_per_s"] > 0 and b["backend"] in ("egl", "osmesa")
    for sub in ("demos", "eval", "targets", "expert"):
        with pytest.raises(SystemExit) as exc:
            cli(["sim", sub, "--help"])
        assert exc.value.code == 0
