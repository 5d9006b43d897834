"""The optimised denoiser the bundle runs (t3dp_core.models.inference): the same actions as DP3's eager path."""

from __future__ import annotations

import pytest
import torch

from t3dp_core.models.dp3 import DP3Config, DP3Policy
from t3dp_core.models.inference import OnnxDenoiser, TracedDenoiser, conv1d_as_matmul, make_denoiser, sample_reference

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _policy(seed: int = 0, **overrides) -> DP3Policy:
    torch.manual_seed(seed)
    cfg = DP3Config(**{"num_points": 64, "cond_dim": 16, "down_dims": (16, 32, 64), "diffusion_step_embed_dim": 32, **overrides})
    return DP3Policy(cfg).eval()


def _obs(cfg: DP3Config, batch: int = 1, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(batch, cfg.n_obs_steps, cfg.num_points, 3, generator=g) - 0.5,
            torch.rand(batch, cfg.n_obs_steps, cfg.state_dim, generator=g) * 2 - 1,
            torch.randn(batch, cfg.cond_dim, generator=g))


def _sample(policy: DP3Policy, obs, seed: int, denoiser=None) -> torch.Tensor:
    with torch.inference_mode():
        return policy.sample(*obs, generator=torch.Generator().manual_seed(seed), denoiser=denoiser)


def test_the_traced_denoiser_gives_the_eager_actions_bit_for_bit_for_every_shape_it_meets():
    policy = _policy()
    denoiser = TracedDenoiser(policy.model)
    for batch, seed in ((1, 0), (1, 1), (3, 2), (1, 3)):
        obs = _obs(policy.cfg, batch, seed)
        assert torch.equal(_sample(policy, obs, seed, denoiser), _sample(policy, obs, seed))
    assert len(denoiser._traces) == 2 and denoiser.matmul_convs == 0  # one trace per shape; none this narrow


def test_the_optimised_sample_equals_dp3s_plain_loop_within_rounding():
    policy = _policy()
    obs = _obs(policy.cfg)
    with torch.inference_mode():
        ref = sample_reference(policy, *obs, generator=torch.Generator().manual_seed(5))
    fast = _sample(policy, obs, 5, make_denoiser(policy.model, "traced"))
    assert (fast - ref).abs().max() < 1e-5 and ref.abs().max() > 0.1


def test_convolutions_as_one_matrix_product_equal_conv1d_and_leave_eager_calls_untouched():
    torch.manual_seed(0)
    x = torch.randn(3, 24, 8)
    for conv in (torch.nn.Conv1d(24, 40, 5, padding=2), torch.nn.Conv1d(24, 24, 3, stride=2, padding=1)):  # block, downsample
        with torch.no_grad():
            assert torch.allclose(conv1d_as_matmul(x, conv), conv(x), atol=1e-5)
    policy = _policy()
    denoiser = TracedDenoiser(policy.model, matmul_min_inner=1)  # every eligible convolution as a product
    obs = _obs(policy.cfg)
    fast = _sample(policy, obs, 0, denoiser)
    assert denoiser.matmul_convs > 10
    assert (fast - _sample(policy, obs, 0)).abs().max() < 1e-4
    # the patch lived only while tracing: the modules run their own conv1d again
    assert all("forward" not in m.__dict__ for m in policy.model.modules())


def test_the_trace_follows_weights_loaded_into_the_model_and_refuses_training_mode():
    policy, other = _policy(0), _policy(1)
    obs = _obs(policy.cfg)
    denoiser = TracedDenoiser(policy.model)
    first = _sample(policy, obs, 0, denoiser)
    policy.load_state_dict(other.state_dict())  # in place, as a checkpoint load does
    assert torch.equal(_sample(policy, obs, 0, denoiser), _sample(other, obs, 0))
    assert not torch.equal(first, _sample(other, obs, 0))
    policy.train()
    with pytest.raises(RuntimeError, match="training mode"):
        _sample(policy, _obs(policy.cfg, batch=2), 0, TracedDenoiser(policy.model))


def test_the_onnx_denoiser_gives_the_eager_actions_within_rounding_and_follows_new_weights():
    """The default backend: ONNX Runtime's chunk equals eager's within float32 rounding for every shape it meets
    (one export per shape), the export leaves the model in eval mode, weights written in place are exported
    again, and a model in training mode is refused."""
    policy, other = _policy(0), _policy(1)
    denoiser = make_denoiser(policy.model, "onnx")
    assert isinstance(denoiser, OnnxDenoiser)
    before = OnnxDenoiser.exports
    for batch, seed in ((1, 0), (1, 1), (3, 2)):
        obs = _obs(policy.cfg, batch, seed)
        eager = _sample(policy, obs, seed)
        assert (_sample(policy, obs, seed, denoiser) - eager).abs().max() < 1e-5 and eager.abs().max() > 0.1
    assert OnnxDenoiser.exports == before + 2 and len(denoiser._sessions) == 2
    assert not any(m.training for m in policy.modules())  # the exporter did not turn dropout & co. back on
    obs = _obs(policy.cfg)
    first = _sample(policy, obs, 0, denoiser)
    policy.load_state_dict(other.state_dict())  # in place, as a checkpoint load does
    moved = _sample(policy, obs, 0, denoiser)
    assert OnnxDenoiser.exports == before + 3  # a new export for the new weights
    assert (moved - _sample(other, obs, 0)).abs().max() < 1e-5 and (moved - first).abs().max() > 1e-3
    policy.train()
    with pytest.raises(RuntimeError, match="training mode"):
        _sample(policy, _obs(policy.cfg, batch=2), 0, OnnxDenoiser(policy.model))


def test_the_onnx_backend_without_onnx_runtime_is_refused_with_what_to_do(monkeypatch):
    from t3dp_core.models import onnx_cpu

    monkeypatch.setattr(onnx_cpu, "available", lambda: False)
    with pytest.raises(ValueError, match="needs the onnxruntime and onnx packages.*or choose inference 'traced'"):
        make_denoiser(_policy().model, "onnx")


def test_an_unknown_backend_is_refused_by_name():
    with pytest.raises(ValueError, match="onnx, traced, eager"):
        make_denoiser(_policy().model, "compiled")
    with pytest.raises(ValueError, match="matmul_min_inner"):
        TracedDenoiser(_policy().model, matmul_min_inner=0)
