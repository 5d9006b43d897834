"""Stage I training end to end on a tiny synthetic dataset: the loss falls, checkpoints and logs appear, resume continues."""

from __future__ import annotations

import json

import numpy as np
import pytest

from t3dp.cli import main as cli
from t3dp_core.checkpoint import read_checkpoint
from t3dp_core.config import load_config
from t3dp_core.data import DemoDataset, DemoWriter, Episode, EpisodeMeta
from t3dp_core.models.behavior import BehaviorEncoderConfig, RewardDecoderConfig
from t3dp_core.training.behavior import BehaviorTrainConfig, train_behavior


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def spec_dataset(tmp_path_factory):
    """Rewards depend on a per-episode target c: r_t = -(x_t - c)^2 with x_t the first joint."""
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("d") / "spec.zarr"
    with DemoWriter(path) as w:
        for e in range(12):
            c = rng.uniform(-1, 1)
            T = 24
            x = np.linspace(-1, 1, T) + rng.normal(0, 0.05, T)
            state = np.zeros((T, 7), np.float32)
            state[:, 0] = x
            cloud = rng.normal(0, 0.05, (T, 512, 3)).astype(np.float32) + [0.3, 0, 0.1]
            w.add(Episode(point_cloud=cloud, state=state, action=state, reward=-((x - c) ** 2),
                          meta=EpisodeMeta(task="toy", spec=(c,), instruction=f"go to {c:.2f}", spec_id=e)))
    return DemoDataset(path)


def tiny_config(**kw) -> BehaviorTrainConfig:
    enc = BehaviorEncoderConfig(d_model=32, out_dim=32, n_heads=2, ff_dim=64, pointnet_dims=(16, 32), state_hidden_dim=16, token_hidden_dim=32, dropout=0.0)
    dec = RewardDecoderConfig(embed_dim=32, pointnet_dims=(16, 32), state_hidden_dim=16, obs_proj_dim=16, act_proj_dim=16, hidden_dims=(64, 64))
    base = dict(window=6, batch_size=32, steps=150, lr=3e-3, eval_every=25, val_windows=64, encoder=enc, decoder=dec)
    base.update(kw)
    return BehaviorTrainConfig(**base)


@pytest.mark.slow
def test_stage1_loss_falls_and_best_checkpoint_is_kept(spec_dataset, tmp_path):
    out = tmp_path / "run"
    result = train_behavior(dataset=spec_dataset, out=out, config=tiny_config(), progress=False)
    assert result.extra["final_train_loss"] < 0.7 * result.extra["first_train_loss"]
    assert result.best_metric < 1.0
    cfg, tensors, norm, extra = read_checkpoint(out / "best", BehaviorTrainConfig)
    assert extra["val_loss"] == pytest.approx(result.best_metric) and extra["step"] == result.best_step
    assert set(extra["val_episodes"]).isdisjoint(extra["train_episodes"])  # validation from held-back training demos
    assert set(norm.keys()) == {"state", "action", "reward"}
    assert cfg.encoder.d_model == 32
    assert (out / "loss.csv").is_file() and (out / "loss.png").stat().st_size > 1000
    assert load_config(BehaviorTrainConfig, out / "config.yaml") == tiny_config()


@pytest.mark.slow
def test_stage1_resume_continues_from_last(spec_dataset, tmp_path):
    out = tmp_path / "run"
    train_behavior(dataset=spec_dataset, out=out, config=tiny_config(steps=50), progress=False)
    result = train_behavior(dataset=spec_dataset, out=out, config=tiny_config(steps=75), resume=True, progress=False)
    assert result.steps == 75
    steps = [int(line.split(",")[0]) for line in (out / "loss.csv").read_text().splitlines()[1:]]
    assert steps == [25, 50, 75]


@pytest.mark.slow
def test_train_behavior_cli_reads_yaml(spec_dataset, tmp_path, capsys):
    from t3dp_core.config import save_config

    cfg_path = save_config(tiny_config(steps=25), tmp_path / "stage1.yaml")
    assert cli(["train", "behavior", "--dataset", str(spec_dataset.path), "--out", str(tmp_path / "r"), "--config", str(cfg_path), "--seed", "3"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["steps"] == 25
    assert load_config(BehaviorTrainConfig, tmp_path / "r" / "config.yaml").seed == 3
