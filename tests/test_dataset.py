"""Demonstration dataset format, samplers and the normaliser."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from t3dp.cli import main as cli
from t3dp_core.data import (
    DatasetError,
    DemoDataset,
    DemoWriter,
    Episode,
    EpisodeMeta,
    MinMaxNormalizer,
    NormalizerError,
    SequenceSampler,
    WindowSampler,
)


def make_episode(T: int, *, spec=(0.3, 0.0), split="train", task="move_pill_bottle", offset=0.0) -> Episode:
    t = np.arange(T, dtype=np.float32)
    state = np.stack([t + offset + j for j in range(7)], axis=1)
    return Episode(
        point_cloud=np.full((T, 512, 3), offset, np.float32) + t[:, None, None],
        state=state,
        action=state + 1,
        reward=-t,
        meta=EpisodeMeta(task=task, spec=spec, instruction=f"place it at {spec}", split=split, source="sim"),
    )


@pytest.fixture
def dataset(tmp_path):
    path = tmp_path / "demos.zarr"
    with DemoWriter(path) as w:
        w.add(make_episode(5, spec=(0.30, 0.00)))
        w.add(make_episode(7, spec=(0.32, 0.05), offset=100))
        w.add(make_episode(6, spec=(0.32, 0.05), offset=200))
        w.add(make_episode(4, spec=(0.25, -0.1), split="heldout", offset=1000))
    return DemoDataset(path)


def test_round_trip_and_episode_boundaries(dataset):
    assert len(dataset) == 4 and dataset.num_frames == 22
    np.testing.assert_array_equal(dataset.episode_ends, [5, 12, 18, 22])
    ep = dataset.episode(1)
    assert len(ep) == 7 and ep.meta.spec == (0.32, 0.05) and ep.meta.split == "train"
    np.testing.assert_array_equal(ep.state, make_episode(7, offset=100).state)
    assert dataset.array("point_cloud").dtype == np.float32 and dataset.array("point_cloud").shape == (22, 512, 3)


def test_summary_counts_per_split(dataset):
    s = dataset.summary()
    assert s["splits"]["train"]["episodes"] == 3 and s["splits"]["train"]["frames"] == 18
    assert s["splits"]["train"]["tasks"]["move_pill_bottle"]["specifications"] == 2
    assert s["splits"]["heldout"]["episodes"] == 1


def test_data_info_cli(dataset, capsys):
    assert cli(["data", "info", str(dataset.path)]) == 0
    out = capsys.readouterr().out
    assert "4 episodes, 22 frames" in out and "train: 3 episodes" in out and "2 specifications" in out


def test_data_info_cli_fails_with_one_line(tmp_path, capsys):
    assert cli(["data", "info", str(tmp_path / "missing.zarr")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dataset not found" in err[0]


def test_a_damaged_dataset_array_is_one_line_naming_the_dataset_and_the_array(dataset, capsys):
    """Damage below the top of the dataset (an array's metadata, a chunk, a missing array) is a DatasetError naming
    the dataset and the array when it is read, not a zarr or JSON traceback."""
    import shutil

    from t3dp_core.data.store import DatasetError

    (dataset.path / "data" / "state" / "zarr.json").write_text("{not json")
    fresh = DemoDataset(dataset.path)
    with pytest.raises(DatasetError, match=r"demos.zarr: data/state is damaged \(JSONDecodeError"):
        fresh.array("state")
    shutil.rmtree(dataset.path / "data" / "action")
    with pytest.raises(DatasetError, match=r"demos.zarr: data/action is missing"):
        DemoDataset(dataset.path).array("action")
    shutil.rmtree(dataset.path / "meta" / "episode_ends")
    assert cli(["data", "info", str(dataset.path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "meta/episode_ends is missing" in err[0], err


def test_writer_refuses_to_overwrite_and_bad_episodes(tmp_path):
    path = tmp_path / "d.zarr"
    DemoWriter(path).close()
    with pytest.raises(DatasetError, match="exists"):
        DemoWriter(path)
    with pytest.raises(DatasetError, match="point_cloud has shape"):
        Episode(point_cloud=np.zeros((3, 100, 3)), state=np.zeros((3, 7)), action=np.zeros((3, 7)), reward=np.zeros(3),
                meta=EpisodeMeta(task="t", spec=(0,), instruction=""))
    with pytest.raises(DatasetError, match="NaN"):
        Episode(point_cloud=np.zeros((3, 512, 3)), state=np.full((3, 7), np.nan), action=np.zeros((3, 7)), reward=np.zeros(3),
                meta=EpisodeMeta(task="t", spec=(0,), instruction=""))
    with pytest.raises(DatasetError, match="split"):
        EpisodeMeta(task="t", spec=(0,), instruction="", split="test")


def test_sequence_sampler_edge_padding_indices():
    s = SequenceSampler(np.array([5, 9]), horizon=4, n_obs_steps=2, n_action_steps=2)
    # Episode 0 (frames 0-4): starts -1..2; episode 1 (frames 5-8): starts -1..1.
    got = [s.indices(i).tolist() for i in range(len(s))]
    assert got == [
        [0, 0, 1, 2], [0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 4],
        [5, 5, 6, 7], [5, 6, 7, 8], [6, 7, 8, 8],
    ]
    assert s.obs_indices(0).tolist() == [0, 0]


def test_sequence_sampler_dp3_defaults():
    s = SequenceSampler(np.array([20]))  # horizon 16, 2 obs, 8 actions: pad 1 before, 7 after
    assert len(s) == 20 - 16 + 1 + 7 + 1
    assert s.indices(0).tolist() == [0] + list(range(15))
    assert s.indices(len(s) - 1).tolist() == list(range(11, 20)) + [19] * 7


def test_sequence_sampler_selects_episodes():
    s = SequenceSampler(np.array([5, 9]), horizon=4, n_obs_steps=2, n_action_steps=2, episodes=[1])
    assert {s.episode_of(i) for i in range(len(s))} == {1} and len(s) == 3


def test_window_sampler_query_outside_window_same_episode():
    ends = np.array([10, 13, 30])
    s = WindowSampler(ends, window=4)
    assert s.skipped == [1]
    rng = np.random.default_rng(0)
    starts = np.array([0, 10, 13])
    seen_before = seen_after = False
    for _ in range(500):
        w = s.sample(rng)
        lo, hi = starts[w.episode], ends[w.episode]
        assert len(w.window) == 4 and np.all(np.diff(w.window) == 1)
        assert lo <= w.window[0] and w.window[-1] < hi and lo <= w.query < hi
        assert w.query not in w.window
        seen_before |= w.query < w.window[0]
        seen_after |= w.query > w.window[-1]
    assert seen_before and seen_after
    with pytest.raises(ValueError, match="longer than the window"):
        WindowSampler(np.array([3]), window=3)


def test_normalizer_round_trip_numpy_and_torch(tmp_path, rng):
    x = rng.normal(size=(100, 7)).astype(np.float32) * [1, 2, 3, 4, 5, 6, 0]  # last dim constant
    norm = MinMaxNormalizer.fit({"action": x})
    y = norm.normalize("action", x)
    assert y.min() >= -1 - 1e-6 and y.max() <= 1 + 1e-6
    np.testing.assert_allclose(y[:, :6].min(0), -1, atol=1e-6)
    np.testing.assert_allclose(y[:, :6].max(0), 1, atol=1e-6)
    np.testing.assert_array_equal(y[:, 6], 0)
    np.testing.assert_allclose(norm.unnormalize("action", y), x, atol=1e-5)
    t = torch.from_numpy(x)
    torch.testing.assert_close(norm.unnormalize("action", norm.normalize("action", t)), t, atol=1e-5, rtol=0)
    loaded = MinMaxNormalizer.load(norm.save(tmp_path / "normalizer.safetensors"))
    np.testing.assert_array_equal(loaded.normalize("action", x), y)
    with pytest.raises(NormalizerError, match="no statistics for 'state'"):
        loaded.normalize("state", x)


def test_normalizer_margin_keeps_the_training_edges_inside_the_clip(rng):
    x = rng.uniform(-2.0, 3.0, size=(200, 7)).astype(np.float32)
    norm = MinMaxNormalizer.fit({"action": x}, margins={"action": 0.1})
    y = norm.normalize("action", x)
    np.testing.assert_allclose(y.max(0), 1 / 1.2, atol=1e-5)  # the training range maps to [-1/1.2, 1/1.2]
    np.testing.assert_allclose(y.min(0), -1 / 1.2, atol=1e-5)
    beyond = x.max(0) + 0.05 * (x.max(0) - x.min(0))  # 5 % past the training range: still reachable under clip(-1, 1)
    assert np.all(norm.normalize("action", beyond) < 1.0)
    np.testing.assert_allclose(norm.unnormalize("action", y), x, atol=1e-5)
    with pytest.raises(NormalizerError, match="margins or min_ranges for keys that are not fitted"):
        MinMaxNormalizer.fit({"action": x}, margins={"state": 0.1})
    with pytest.raises(NormalizerError, match="must be a finite value >= 0"):
        MinMaxNormalizer.fit({"action": x}, margins={"action": -0.1})


def test_a_dimension_the_data_barely_moves_is_normalised_over_the_minimum_range(rng):
    """A joint the demonstrations never move (3.5 mrad of jitter) must not map its jitter onto [-1, 1]: with a
    0.2 rad floor a 0.36 mrad change is 0.0036 in normalised units, not 0.2; wider dimensions are untouched."""
    x = np.stack([rng.uniform(-0.5, 0.6, 500), rng.uniform(-0.0015, 0.0019, 500)], axis=1).astype(np.float32)
    bare = MinMaxNormalizer.fit({"state": x})
    floored = MinMaxNormalizer.fit({"state": x}, min_ranges={"state": [0.2, 0.2]})
    step = np.array([[0.0, 0.00036]], np.float32)
    base = x[:1]
    assert abs(float((bare.normalize("state", base + step) - bare.normalize("state", base))[0, 1])) > 0.2
    assert abs(float((floored.normalize("state", base + step) - floored.normalize("state", base))[0, 1])) < 0.004
    np.testing.assert_allclose(floored.stats["state"][0][0], bare.stats["state"][0][0])  # 1.1 rad wide: unchanged
    lo, hi = floored.stats["state"][0][1], floored.stats["state"][1][1]
    assert hi - lo == pytest.approx(0.2) and (lo + hi) / 2 == pytest.approx((x[:, 1].min() + x[:, 1].max()) / 2, abs=1e-6)
    np.testing.assert_allclose(floored.unnormalize("state", floored.normalize("state", x)), x, atol=1e-6)
    with pytest.raises(NormalizerError, match="finite values >= 0"):
        MinMaxNormalizer.fit({"state": x}, min_ranges={"state": -1.0})


def test_vectorised_batch_indices_equal_the_per_sequence_ones():
    sampler = SequenceSampler(np.array([5, 20, 23, 40]), horizon=16, n_obs_steps=2, n_action_steps=8)
    which = np.arange(len(sampler))
    idx, eps = sampler.batch_indices(which)
    np.testing.assert_array_equal(idx, np.stack([sampler.indices(i) for i in which]))
    np.testing.assert_array_equal(eps, [sampler.episode_of(i) for i in which])


def test_normalizer_fits_training_split_only(dataset):
    norm = MinMaxNormalizer.fit_dataset(dataset, keys=("state",), split="train")
    lo, hi = norm.stats["state"]
    assert hi[0] == 205  # heldout episode (offset 1000) not used
    assert lo[0] == 0


def test_a_failed_write_leaves_no_dataset_and_keeps_the_old_one(tmp_path):
    """DemoWriter is atomic: an error inside the block (a bad bag in to-dataset) leaves nothing half-written, and
    an overwrite that fails keeps the dataset that was there."""
    from toy_data import write_toy_dataset

    src = write_toy_dataset(tmp_path / "src.zarr", episodes=4)
    out = tmp_path / "out"
    out.mkdir()
    path = out / "d.zarr"
    with pytest.raises(RuntimeError, match="bad bag"):
        with DemoWriter(path) as w:
            w.add(src.episode(0))
            raise RuntimeError("bad bag")
    assert list(out.iterdir()) == []
    with DemoWriter(path) as w:
        w.add(src.episode(0))
        w.add(src.episode(1))
    with pytest.raises(RuntimeError):
        with DemoWriter(path, overwrite=True) as w:
            w.add(src.episode(2))
            raise RuntimeError("bad bag")
    assert len(DemoDataset(path)) == 2 and [p.name for p in out.iterdir()] == ["d.zarr"]
    with DemoWriter(path, overwrite=True) as w:
        w.add(src.episode(3))
    assert len(DemoDataset(path)) == 1 and [p.name for p in out.iterdir()] == ["d.zarr"]
    assert DemoDataset(path).episode(0).meta.spec == src.episode(3).meta.spec


def test_observation_stride_reaches_back_from_the_current_frame_and_pads_at_the_episode_start():
    s = SequenceSampler(np.array([30, 50]), horizon=16, n_obs_steps=2, n_action_steps=8, obs_stride=8)
    for i in range(len(s)):
        seq, obs = s.indices(i), s.obs_indices(i)
        start = 0 if s.episode_of(i) == 0 else 30
        assert obs[-1] == seq[1]  # the current frame: index n_obs_steps - 1 of the sequence
        assert obs[0] == max(seq[1] - 8, start)  # one stride earlier, clipped to the episode's first frame
    which = np.arange(len(s))
    assert np.array_equal(s.batch_obs_indices(which), np.stack([s.obs_indices(int(i)) for i in which]))
    plain = SequenceSampler(np.array([30, 50]), horizon=16, n_obs_steps=2, n_action_steps=8)
    assert all(np.array_equal(plain.obs_indices(i), plain.indices(i)[:2]) for i in range(len(plain)))
    with pytest.raises(ValueError, match="obs_stride"):
        SequenceSampler(np.array([30]), obs_stride=0)
