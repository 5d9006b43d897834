"""Tests of the stage I behaviour encoder and reward decoder (t3dp_core.models.behavior)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from t3dp_core.config import load_config
from t3dp_core.models.behavior import (
    BehaviorEncoder,
    BehaviorEncoderConfig,
    BehaviorModel,
    BehaviorOutput,
    RewardDecoder,
    RewardDecoderConfig,
    encode_trajectory,
)

P = 32  # points per cloud in tests
D = 32  # model width in tests


def small_config(**kw) -> BehaviorEncoderConfig:
    base = dict(num_points=P, d_model=D, out_dim=24, n_heads=4, ff_dim=64, max_timesteps=64,
                pointnet_dims=(16, 32), state_hidden_dim=16, token_hidden_dim=32)
    base.update(kw)
    return BehaviorEncoderConfig(**base)


def window(b: int, l: int, *, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(b, l, P, 3, generator=g) * 0.3,
        torch.randn(b, l, 7, generator=g),
        torch.randn(b, l, 7, generator=g),
        torch.randn(b, l, generator=g),
    )


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture()
def encoder() -> BehaviorEncoder:
    torch.manual_seed(0)
    return BehaviorEncoder(small_config()).eval()


def test_default_config_matches_paper() -> None:
    cfg = BehaviorEncoderConfig()
    assert (cfg.num_points, cfg.state_dim, cfg.action_dim) == (512, 7, 7)
    assert (cfg.d_model, cfg.out_dim, cfg.n_layers, cfg.n_heads, cfg.dropout) == (256, 256, 2, 4, 0.1)
    assert cfg.max_timesteps >= 400
    enc = BehaviorEncoder(cfg)
    assert len(enc.transformer.layers) == 2
    assert enc.transformer.layers[0].self_attn.num_heads == 4
    assert RewardDecoderConfig().hidden_dims == (256, 256)
    # loadable from a YAML-like mapping (tuples from lists)
    cfg2 = load_config(BehaviorEncoderConfig, {"num_points": 64, "pointnet_dims": [8, 16]})
    assert cfg2.pointnet_dims == (8, 16) and cfg2.num_points == 64
    from t3dp_core.config import ConfigError
    from t3dp_core.training.pipeline import PipelineConfig

    with pytest.raises(ConfigError, match="unknown key 'num_point' \\(did you mean 'num_points'\\?\\)"):
        load_config(BehaviorEncoderConfig, {"num_point": 64})
    with pytest.raises(ConfigError, match="PipelineConfig.policy: unknown key 'step' \\(did you mean 'steps'\\?\\)"):
        load_config(PipelineConfig, {"policy": {"step": 10}})  # a nested config names its section
    with pytest.raises(ValueError, match="n_heads"):
        BehaviorEncoderConfig(d_model=30, n_heads=4)


def test_shapes(encoder: BehaviorEncoder) -> None:
    b, l = 3, 5
    out = encoder(*window(b, l))
    assert isinstance(out, BehaviorOutput)
    assert out.embedding.shape == (b, 24)
    assert out.hidden.shape == (b, 3 * l, 24)
    assert out.token_mask.shape == (b, 3 * l) and out.token_mask.dtype == torch.bool and out.token_mask.all()
    assert out.state_action_hidden.shape == (b, 2 * l, 24)
    assert out.state_action_mask.shape == (b, 2 * l)
    assert out.timestep_mask.shape == (b, l)
    assert out.num_timesteps == l
    torch.testing.assert_close(out.embedding, out.hidden.mean(dim=1))


def test_token_order_and_shared_timestep_position(encoder: BehaviorEncoder) -> None:
    l = 4
    assert encoder.token_timesteps(l).tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert encoder.token_types(l).tolist() == [0, 1, 2] * l
    inputs = window(2, l)
    with torch.no_grad():
        encoder.timestep_embedding.weight.zero_()
        base, _ = encoder.tokenize(*inputs)
        pos = torch.randn_like(encoder.timestep_embedding.weight)
        encoder.timestep_embedding.weight.copy_(pos)
        shifted, _ = encoder.tokenize(*inputs)
    diff = (shifted - base)[0]  # (3L, D): exactly the position embedding each token received
    expected = pos[encoder.token_timesteps(l)]
    torch.testing.assert_close(diff, expected, atol=1e-5, rtol=1e-5)
    # token order (s, a, r): tokens 0/1/2 of a timestep come from the state/action/reward tokenizers
    with torch.no_grad():
        encoder.timestep_embedding.weight.zero_()
        encoder.type_embedding.weight.zero_()
        tok, _ = encoder.tokenize(*inputs)
        pc, st, ac, rw = inputs
        t = 2
        s_ref = encoder.state_tokenizer(pc[:, t], st[:, t])
        a_ref = encoder.action_tokenizer(ac[:, t])
        r_ref = encoder.reward_tokenizer(rw[:, t, None])
    torch.testing.assert_close(tok[:, 3 * t], s_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(tok[:, 3 * t + 1], a_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(tok[:, 3 * t + 2], r_ref, atol=1e-5, rtol=1e-5)


def test_temporal_order_matters(encoder: BehaviorEncoder) -> None:
    pc, st, ac, rw = window(1, 6)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    with torch.no_grad():
        e = encoder(pc, st, ac, rw).embedding
        e_perm = encoder(pc[:, perm], st[:, perm], ac[:, perm], rw[:, perm]).embedding
        # without the temporal positions the model would be permutation-invariant after mean pooling
        encoder.timestep_embedding.weight.zero_()
        e0 = encoder(pc, st, ac, rw).embedding
        e0_perm = encoder(pc[:, perm], st[:, perm], ac[:, perm], rw[:, perm]).embedding
    assert (e - e_perm).abs().max() > 1e-3
    torch.testing.assert_close(e0, e0_perm, atol=1e-5, rtol=1e-4)


def test_padding_invariance(encoder: BehaviorEncoder) -> None:
    pc, st, ac, rw = window(1, 5, seed=1)
    gpc, gst, gac, grw = window(1, 3, seed=2)
    gpc = gpc * 100.0
    gst[0, 1] = float("nan")  # garbage may even be non-finite
    ppc, pst, pac, prw = (torch.cat([x, g], dim=1) for x, g in ((pc, gpc), (st, gst), (ac, gac), (rw, grw)))
    mask = torch.tensor([[True] * 5 + [False] * 3])
    # a second, fully valid row in the same batch
    opc, ost, oac, orw = window(1, 8, seed=3)
    with torch.no_grad():
        ref = encoder(pc, st, ac, rw)
        padded = encoder(
            torch.cat([ppc, opc]), torch.cat([pst, ost]), torch.cat([pac, oac]), torch.cat([prw, orw]),
            torch.cat([mask, torch.ones_like(mask)]),
        )
        other = encoder(opc, ost, oac, orw)
    torch.testing.assert_close(padded.embedding[:1], ref.embedding, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(padded.hidden[:1, :15], ref.hidden, atol=1e-5, rtol=1e-4)
    assert torch.all(padded.hidden[0, 15:] == 0)
    assert padded.token_mask[0].tolist() == [True] * 15 + [False] * 9
    torch.testing.assert_close(padded.state_action_hidden[:1, :10], ref.state_action_hidden, atol=1e-5, rtol=1e-4)
    assert padded.state_action_mask[0].tolist() == [True] * 10 + [False] * 6
    torch.testing.assert_close(padded.embedding[1:], other.embedding, atol=1e-5, rtol=1e-4)
    assert torch.isfinite(padded.hidden).all()


def test_padding_gradients_finite() -> None:
    torch.manual_seed(0)
    enc = BehaviorEncoder(small_config()).train()
    pc, st, ac, rw = window(2, 4)
    st[0, 3] = float("nan")
    mask = torch.tensor([[True, True, True, False], [True, True, True, True]])
    enc(pc, st, ac, rw, mask).embedding.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)


def test_state_action_hidden_excludes_reward(encoder: BehaviorEncoder) -> None:
    l = 4
    out = encoder(*window(2, l))
    idx = [i for t in range(l) for i in (3 * t, 3 * t + 1)]
    torch.testing.assert_close(out.state_action_hidden, out.hidden[:, idx])
    reward_idx = [3 * t + 2 for t in range(l)]
    sa = out.state_action_hidden
    for r in reward_idx:
        assert not torch.isclose(sa, out.hidden[:, r : r + 1]).all(dim=-1).any()


def test_deterministic_eval_and_encode_trajectory(encoder: BehaviorEncoder) -> None:
    pc, st, ac, rw = window(1, 7)
    with torch.no_grad():
        a = encoder(pc, st, ac, rw)
        b = encoder(pc, st, ac, rw)
        c = encoder(pc, st, ac, rw, point_chunk=3)
    assert torch.equal(a.embedding, b.embedding) and torch.equal(a.hidden, b.hidden)
    torch.testing.assert_close(c.hidden, a.hidden, atol=1e-5, rtol=1e-4)
    encoder.train()
    traj = encode_trajectory(encoder, pc[0], st[0], ac[0], rw[0].numpy(), chunk=2)
    assert encoder.training  # mode restored
    assert not traj.embedding.requires_grad
    torch.testing.assert_close(traj.embedding, a.embedding, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(traj.state_action_hidden, a.state_action_hidden, atol=1e-5, rtol=1e-4)
    # dropout on in train mode -> outputs differ from eval
    assert not torch.allclose(encoder(pc, st, ac, rw).embedding, a.embedding)


def test_shape_errors(encoder: BehaviorEncoder) -> None:
    pc, st, ac, rw = window(2, 3)
    with pytest.raises(ValueError, match="point_cloud"):
        encoder(pc[:, :, :10], st, ac, rw)
    with pytest.raises(ValueError, match="state"):
        encoder(pc, st[..., :6], ac, rw)
    with pytest.raises(ValueError, match="action"):
        encoder(pc, st, ac[:1], rw)
    with pytest.raises(ValueError, match="reward"):
        encoder(pc, st, ac, rw[..., None])
    with pytest.raises(ValueError, match="mask"):
        encoder(pc, st, ac, rw, torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(TypeError, match="mask"):
        encoder(pc, st, ac, rw, torch.ones(2, 3))
    with pytest.raises(ValueError, match="valid timestep"):
        encoder(pc, st, ac, rw, torch.tensor([[True, False, False], [False, False, False]]))
    with pytest.raises(ValueError, match="max_timesteps"):
        encoder(*window(1, 65))
    dec = RewardDecoder(RewardDecoderConfig(num_points=P, embed_dim=24, pointnet_dims=(8,), hidden_dims=(16, 16)))
    with pytest.raises(ValueError, match="embedding"):
        dec(torch.zeros(2, 23), pc[:, 0], st[:, 0], ac[:, 0])
    with pytest.raises(ValueError, match="action"):
        dec(torch.zeros(2, 24), pc[:, 0], st[:, 0], ac[:1, 0])
    with pytest.raises(ValueError, match="embed_dim"):
        BehaviorModel(small_config(), RewardDecoderConfig(num_points=P, embed_dim=25))


def synthetic_batch(n: int, l: int, *, seed: int) -> dict[str, torch.Tensor]:
    """Reward r = c * a[0] + 0.5 * c with a per-episode specification c ~ U(-1, 1), visible only via window rewards."""
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(n, generator=g) * 2 - 1
    w_act = torch.randn(n, l, 7, generator=g)
    q_act = torch.randn(n, 7, generator=g)
    return {
        "window_point_cloud": torch.randn(n, l, P, 3, generator=g) * 0.3,
        "window_state": torch.randn(n, l, 7, generator=g),
        "window_action": w_act,
        "window_reward": c[:, None] * (w_act[..., 0] + 0.5),
        "window_mask": torch.ones(n, l, dtype=torch.bool),
        "query_point_cloud": torch.randn(n, P, 3, generator=g) * 0.3,
        "query_state": torch.randn(n, 7, generator=g),
        "query_action": q_act,
        "query_reward": c * (q_act[:, 0] + 0.5),
    }


@pytest.mark.slow
def test_reward_decoder_overfits_specification() -> None:
    torch.manual_seed(0)
    enc_cfg = small_config(dropout=0.0, out_dim=D)
    dec_cfg = RewardDecoderConfig(num_points=P, embed_dim=D, pointnet_dims=(16, 32), state_hidden_dim=16,
                                  obs_proj_dim=32, act_proj_dim=32, hidden_dims=(64, 64))
    model = BehaviorModel(enc_cfg, dec_cfg)
    batch = synthetic_batch(32, 4, seed=0)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    model.train()
    with torch.no_grad():
        first = model.loss(batch).item()
    for _ in range(150):
        opt.zero_grad()
        loss = model.loss(batch)
        loss.backward()
        opt.step()
    with torch.no_grad():
        final = model.loss(batch).item()
    assert np.isfinite(final)
    assert final < first / 10, (first, final)
    with pytest.raises(KeyError, match="query_action"):
        model.loss({k: v for k, v in batch.items() if k != "query_action"})
