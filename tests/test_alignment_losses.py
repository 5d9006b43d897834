"""Stage II alignment losses against hand-computed values (explicit python loops, float64 math)."""

from __future__ import annotations

import math

import pytest
import torch

from t3dp_core.models.alignment_losses import (
    AlignmentLoss,
    AlignmentLossConfig,
    LearnableTemperature,
    alignment_loss,
    global_infonce,
    late_interaction_scores,
    lme,
    outcome_targets,
    local_alignment_loss,
)

# ------------------------------------------------------------------------------------------------ references


def ref_lme(values: list[float], beta: float) -> float:
    return math.log(sum(math.exp(beta * v) for v in values) / len(values)) / beta


def ref_cos(a: list[float], b: list[float]) -> float:
    dot = sum(x * y for x, y in zip(a, b))
    return dot / (math.sqrt(sum(x * x for x in a)) * math.sqrt(sum(y * y for y in b)))


def ref_bidirectional(rows: list[list[float]], cols: list[list[float]], temp: float, spec: list[int] | None) -> float:
    """-(1/2B) sum_b [log softmax_q rows[b][q] at b + log softmax_q cols[q][b] at b], same-spec q != b skipped."""
    B = len(rows)
    keep = lambda b, q: q == b or spec is None or spec[q] != spec[b]  # noqa: E731
    total = 0.0
    for b in range(B):
        num = math.exp(rows[b][b] / temp)
        den = sum(math.exp(rows[b][q] / temp) for q in range(B) if keep(b, q))
        total += math.log(num / den)
        num = math.exp(cols[b][b] / temp)
        den = sum(math.exp(cols[q][b] / temp) for q in range(B) if keep(b, q))
        total += math.log(num / den)
    return -total / (2 * B)


def ref_scores(Z, zm, E, em, beta):
    """Loops over (b, q): S_t2l[b][q] = mean_i LME_j s_ij, S_l2t[b][q] = mean_j LME_i s_ij (valid entries)."""
    B = len(Z)
    t2l = [[0.0] * B for _ in range(B)]
    l2t = [[0.0] * B for _ in range(B)]
    for b in range(B):
        zi = [Z[b][i] for i in range(len(Z[b])) if zm[b][i]]
        for q in range(B):
            ej = [E[q][j] for j in range(len(E[q])) if em[q][j]]
            t2l[b][q] = sum(ref_lme([ref_cos(z, e) for e in ej], beta) for z in zi) / len(zi)
            l2t[b][q] = sum(ref_lme([ref_cos(z, e) for z in zi], beta) for e in ej) / len(ej)
    return t2l, l2t


@pytest.fixture
def tiny_batch():
    g = torch.Generator().manual_seed(3)
    B, N, M, D = 3, 4, 3, 5
    Z = torch.randn(B, N, D, generator=g, dtype=torch.float64)
    E = torch.randn(B, M, D, generator=g, dtype=torch.float64)
    zm = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 1, 0]], dtype=torch.bool)
    em = torch.tensor([[1, 1, 1], [1, 0, 0], [1, 1, 0]], dtype=torch.bool)
    return Z, zm, E, em


# ------------------------------------------------------------------------------------------------ LME


def test_lme_matches_formula_and_ignores_masked_entries() -> None:
    x = torch.tensor([[0.3, -1.2, 0.8, 2.0], [1.5, 0.1, -0.4, 0.0]], dtype=torch.float64)
    got = lme(x, 3.0, dim=-1)
    for r in range(2):
        assert got[r].item() == pytest.approx(ref_lme(x[r].tolist(), 3.0), abs=1e-12)
    mask = torch.tensor([[True, False, True, False], [False, True, True, True]])
    poisoned = x.masked_fill(~mask, 1e6)  # a masked entry would dominate if it leaked in
    got = lme(poisoned, 3.0, dim=-1, mask=mask)
    assert got[0].item() == pytest.approx(ref_lme([0.3, 0.8], 3.0), abs=1e-12)
    assert got[1].item() == pytest.approx(ref_lme([0.1, -0.4, 0.0], 3.0), abs=1e-12)
    # reduce along dim 0 with a broadcast mask
    got0 = lme(x, 2.0, dim=0, mask=torch.tensor([[True], [True]]))
    assert got0[2].item() == pytest.approx(ref_lme([0.8, -0.4], 2.0), abs=1e-12)


def test_lme_limits_in_float32() -> None:
    x = torch.tensor([[0.3, -1.2, 0.8, 2.0, 0.5], [0.9, 0.91, -3.0, 0.2, 0.0]])
    mask = torch.tensor([[True, True, True, False, True], [True, True, True, True, True]])
    hi = lme(x, 1e4, dim=-1, mask=mask)
    assert hi.tolist() == pytest.approx([0.8, 0.91], abs=1e-3)  # -> masked max (2.0 is masked out)
    lo = lme(x, 1e-4, dim=-1, mask=mask)
    assert lo[0].item() == pytest.approx((0.3 - 1.2 + 0.8 + 0.5) / 4, abs=1e-4)  # -> masked mean (gap ~ beta var/2)
    assert lo[1].item() == pytest.approx(sum(x[1].tolist()) / 5, abs=5e-4)
    # and float32 keeps the digits a naive (logsumexp - log K) / beta would lose at this beta
    assert lo[0].item() == pytest.approx(ref_lme([0.3, -1.2, 0.8, 0.5], 1e-4), abs=1e-6)
    assert lo[1].item() == pytest.approx(ref_lme([float(v) for v in x[1].tolist()], 1e-4), abs=1e-6)
    assert torch.isfinite(lme(x * 100, 1e4)).all()  # no overflow


def test_lme_rejects_bad_input() -> None:
    x = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="beta"):
        lme(x, 0.0)
    with pytest.raises(ValueError, match="no valid"):
        lme(x, 1.0, mask=torch.tensor([[True, False, False], [False, False, False]]))


def test_lme_gradient_is_softmax_weights() -> None:
    x = torch.tensor([0.2, 0.5, -0.1], dtype=torch.float64, requires_grad=True)
    lme(x, 4.0).backward()
    w = [math.exp(4.0 * v) for v in (0.2, 0.5, -0.1)]
    assert x.grad.tolist() == pytest.approx([v / sum(w) for v in w], abs=1e-12)


# ------------------------------------------------------------------------------------------------ global


def _global_ref(c_tau: torch.Tensor, c_l: torch.Tensor, temp: float, spec=None) -> float:
    B = c_tau.shape[0]
    cos = [[ref_cos(c_tau[b].tolist(), c_l[q].tolist()) for q in range(B)] for b in range(B)]
    return ref_bidirectional(cos, cos, temp, spec)


def test_global_infonce_matches_hand_computation() -> None:
    c_tau = torch.tensor([[1.0, 0.0, 0.5], [0.2, 1.0, -0.3], [-0.7, 0.4, 1.0], [0.3, 0.3, 0.3]], dtype=torch.float64)
    c_l = torch.tensor([[0.9, 0.1, 0.2], [1.0, 0.8, 0.0], [-0.2, 0.1, 0.9], [0.0, -1.0, 0.4]], dtype=torch.float64)
    got = global_infonce(c_tau, c_l, math.log(0.1))
    assert got.item() == pytest.approx(_global_ref(c_tau, c_l, 0.1), abs=1e-6)
    # scaling an embedding does not change the loss (cosine logits)
    assert global_infonce(c_tau * 3.0, c_l, math.log(0.1)).item() == pytest.approx(got.item(), abs=1e-6)


def test_global_infonce_same_spec_items_are_not_negatives() -> None:
    g = torch.Generator().manual_seed(0)
    c_tau = torch.randn(4, 6, generator=g, dtype=torch.float64)
    c_l = torch.randn(4, 6, generator=g, dtype=torch.float64)
    spec = torch.tensor([7, 7, 1, 2])
    masked = global_infonce(c_tau, c_l, math.log(0.2), spec)
    assert masked.item() == pytest.approx(_global_ref(c_tau, c_l, 0.2, spec.tolist()), abs=1e-6)
    plain = global_infonce(c_tau, c_l, math.log(0.2))
    assert plain.item() == pytest.approx(_global_ref(c_tau, c_l, 0.2), abs=1e-6)
    assert abs(masked.item() - plain.item()) > 1e-3
    # all-distinct ids are the same as no ids
    assert global_infonce(c_tau, c_l, math.log(0.2), torch.arange(4)).item() == pytest.approx(plain.item(), abs=1e-9)


def test_outcome_targets_weigh_neighbours_by_distance_and_rows_sum_to_one() -> None:
    # three demos ending on a line 1 cm and 10 cm apart, and a duplicate of the first
    o = torch.tensor([[0.30, 0.00, 0.1], [0.31, 0.00, 0.1], [0.40, 0.00, 0.1], [0.30, 0.00, 0.1]])
    p = outcome_targets(o, 0.03)
    assert torch.allclose(p.sum(1), torch.ones(4))
    assert p[0, 0] == pytest.approx(p[0, 3].item())  # a duplicate specification is a positive, not removed
    assert p[0, 1] > 0.3 * p[0, 0] and p[0, 2] < 0.01 * p[0, 0]  # 1 cm: near-positive, 10 cm: negative
    # sigma -> 0 gives the one-hot targets of the paper's loss (duplicates shared)
    sharp = outcome_targets(o, 1e-4)
    assert torch.allclose(sharp[1], torch.tensor([0.0, 1.0, 0.0, 0.0]), atol=1e-6)
    with pytest.raises(ValueError, match="sigma"):
        outcome_targets(o, 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        outcome_targets(torch.tensor([[float("nan"), 0.0]]), 0.03)


def test_soft_global_infonce_matches_hand_computation_and_one_hot_targets_give_the_plain_loss() -> None:
    g = torch.Generator().manual_seed(3)
    c_tau = torch.randn(4, 5, generator=g, dtype=torch.float64)
    c_l = torch.randn(4, 5, generator=g, dtype=torch.float64)
    t = 0.1
    targets = outcome_targets(torch.tensor([[0.0], [0.02], [0.5], [0.52]], dtype=torch.float64), 0.02)
    logits = torch.nn.functional.normalize(c_tau, dim=-1) @ torch.nn.functional.normalize(c_l, dim=-1).t() / t
    ref = 0.0
    for b in range(4):
        for q in range(4):
            ref -= targets[b, q].item() * (math.log(math.exp(logits[b, q]) / sum(math.exp(logits[b, k]) for k in range(4)))
                                           + math.log(math.exp(logits[q, b]) / sum(math.exp(logits[k, b]) for k in range(4))))
    got = global_infonce(c_tau, c_l, math.log(t), targets=targets)
    assert got.item() == pytest.approx(ref / 8, abs=1e-6)
    assert global_infonce(c_tau, c_l, math.log(t), targets=torch.eye(4, dtype=torch.float64)).item() == pytest.approx(
        global_infonce(c_tau, c_l, math.log(t)).item(), abs=1e-9)
    with pytest.raises(ValueError, match="targets must have shape"):
        global_infonce(c_tau, c_l, math.log(t), targets=torch.eye(3, dtype=torch.float64))


def test_soft_targets_pull_neighbouring_instructions_together() -> None:
    """Optimising the soft loss from random instruction embeddings makes instructions whose demos ended near each
    other closer than under the one-hot loss (what lets the text space interpolate)."""
    c_tau = torch.nn.functional.normalize(torch.randn(6, 8, generator=torch.Generator().manual_seed(0)), dim=-1)
    outcomes = torch.tensor([[0.0], [0.01], [0.2], [0.21], [0.4], [0.41]])

    def fit(targets):
        c_l = torch.randn(6, 8, generator=torch.Generator().manual_seed(1)).requires_grad_()
        opt = torch.optim.Adam([c_l], lr=0.05)
        for _ in range(300):
            opt.zero_grad()
            global_infonce(c_tau, c_l, math.log(0.1), targets=targets).backward()
            opt.step()
        e = torch.nn.functional.normalize(c_l.detach(), dim=-1)
        return float((e[0] @ e[1] + e[2] @ e[3] + e[4] @ e[5]) / 3)

    assert fit(outcome_targets(outcomes, 0.02)) > fit(torch.eye(6)) + 0.2


def test_learnable_temperature_gets_gradient_and_is_clamped() -> None:
    temp = LearnableTemperature()
    assert temp.temperature.item() == pytest.approx(0.02, rel=1e-6)
    g = torch.Generator().manual_seed(1)
    loss = global_infonce(torch.randn(5, 8, generator=g), torch.randn(5, 8, generator=g), temp)
    loss.backward()
    assert temp.log_temperature.grad is not None and temp.log_temperature.grad.abs().item() > 0
    with torch.no_grad():
        temp.log_temperature.fill_(math.log(1e-6))
    assert temp.temperature.item() == pytest.approx(0.005)
    with torch.no_grad():
        temp.log_temperature.fill_(math.log(50.0))
    assert temp.temperature.item() == pytest.approx(1.0)
    # a raw log-temperature is clamped the same way: log(1e-6) behaves like gamma = 0.005
    c = torch.randn(3, 4, generator=g)
    assert global_infonce(c, c.flip(0), math.log(1e-6)).item() == pytest.approx(
        global_infonce(c, c.flip(0), math.log(0.005)).item(), rel=1e-5
    )
    with pytest.raises(ValueError):
        LearnableTemperature(0.001)


# ------------------------------------------------------------------------------------------------ local


def test_late_interaction_both_directions_match_loops(tiny_batch) -> None:
    Z, zm, E, em = tiny_batch
    t2l, l2t = late_interaction_scores(Z, zm, E, em, beta=20.0)
    assert t2l.shape == (3, 3) and l2t.shape == (3, 3)
    r_t2l, r_l2t = ref_scores(Z.tolist(), zm.tolist(), E.tolist(), em.tolist(), 20.0)
    assert t2l.tolist() == [pytest.approx(row, abs=1e-9) for row in r_t2l]
    assert l2t.tolist() == [pytest.approx(row, abs=1e-9) for row in r_l2t]
    assert (t2l - l2t).abs().max().item() > 1e-2  # the two directions genuinely differ here


def test_late_interaction_asymmetric_example() -> None:
    """One behaviour state matching one of two tokens: tau->l sees a perfect match, l->tau averages a miss in."""
    Z = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)  # (1, 1, 2)
    E = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]], dtype=torch.float64)  # (1, 2, 2): s = [1, 0]
    t2l, l2t = late_interaction_scores(Z, None, E, None, beta=20.0)
    assert t2l.item() == pytest.approx(ref_lme([1.0, 0.0], 20.0), abs=1e-12)  # ~ 1 - log2/20
    assert l2t.item() == pytest.approx(0.5, abs=1e-12)  # mean_j of LME over a single i = mean(1, 0)


def test_late_interaction_padding_is_ignored(tiny_batch) -> None:
    Z, zm, E, em = tiny_batch
    Zp = Z.masked_fill(~zm[..., None], 123.0)
    Ep = E.masked_fill(~em[..., None], -55.0)
    a = late_interaction_scores(Z, zm, E, em)
    b = late_interaction_scores(Zp, zm, Ep, em)
    torch.testing.assert_close(a[0], b[0])
    torch.testing.assert_close(a[1], b[1])


def test_local_alignment_loss_matches_hand_computation(tiny_batch) -> None:
    Z, zm, E, em = tiny_batch
    r_t2l, r_l2t = ref_scores(Z.tolist(), zm.tolist(), E.tolist(), em.tolist(), 20.0)
    got = local_alignment_loss(Z, zm, E, em, beta=20.0, temperature=0.07)
    assert got.item() == pytest.approx(ref_bidirectional(r_t2l, r_l2t, 0.07, None), abs=1e-8)
    spec = [4, 4, 9]
    masked = local_alignment_loss(Z, zm, E, em, beta=20.0, temperature=0.07, spec_ids=torch.tensor(spec))
    assert masked.item() == pytest.approx(ref_bidirectional(r_t2l, r_l2t, 0.07, spec), abs=1e-8)
    assert abs(masked.item() - got.item()) > 1e-3


def test_chunked_scores_and_gradients_match_single_block(tiny_batch) -> None:
    Z, zm, E, em = tiny_batch
    E1 = E.clone().requires_grad_(True)
    E2 = E.clone().requires_grad_(True)
    full = late_interaction_scores(Z, zm, E1, em, chunk_elements=10**9)
    chunked = late_interaction_scores(Z, zm, E2, em, chunk_elements=1, use_checkpoint=True)  # one item per chunk
    torch.testing.assert_close(full[0], chunked[0])
    torch.testing.assert_close(full[1], chunked[1])
    (full[0].sum() + 2 * full[1].sum()).backward()
    (chunked[0].sum() + 2 * chunked[1].sum()).backward()
    torch.testing.assert_close(E1.grad, E2.grad)


def test_local_scores_fit_at_realistic_size() -> None:
    g = torch.Generator().manual_seed(0)
    B, N, M, D = 32, 300, 40, 256
    Z = torch.randn(B, N, D, generator=g)
    E = torch.randn(B, M, D, generator=g)
    zm = torch.arange(N)[None, :] < torch.randint(50, N + 1, (B, 1), generator=g)
    em = torch.arange(M)[None, :] < torch.randint(5, M + 1, (B, 1), generator=g)
    with torch.no_grad():
        t2l, l2t = late_interaction_scores(Z, zm, E, em, beta=20.0, chunk_elements=1 << 22)
    assert t2l.shape == (B, B) and torch.isfinite(t2l).all() and torch.isfinite(l2t).all()
    assert (t2l.abs() <= 1.0 + 1e-5).all()


def test_mask_validation() -> None:
    Z = torch.randn(2, 3, 4)
    E = torch.randn(2, 2, 4)
    with pytest.raises(ValueError, match=r"z_mask: batch items \[1\]"):
        late_interaction_scores(Z, torch.tensor([[True, False, False], [False, False, False]]), E, None)
    with pytest.raises(TypeError, match="bool"):
        late_interaction_scores(Z, torch.ones(2, 3), E, None)
    with pytest.raises(ValueError, match="spec_ids"):
        local_alignment_loss(Z, None, E, None, spec_ids=torch.tensor([0, 1, 2]))


# ------------------------------------------------------------------------------------------------ combined


def test_alignment_loss_combines_global_and_local(tiny_batch) -> None:
    Z, zm, E, em = tiny_batch
    g = torch.Generator().manual_seed(5)
    c_tau = torch.randn(3, 5, generator=g, dtype=torch.float64)
    c_l = torch.randn(3, 5, generator=g, dtype=torch.float64)
    spec = torch.tensor([0, 0, 1])
    out = alignment_loss(c_tau, c_l, Z, zm, E, em, math.log(0.02), spec_ids=spec)
    r_t2l, r_l2t = ref_scores(Z.tolist(), zm.tolist(), E.tolist(), em.tolist(), 20.0)
    ref_local = ref_bidirectional(r_t2l, r_l2t, 0.07, spec.tolist())
    ref_global = _global_ref(c_tau, c_l, 0.02, spec.tolist())
    assert out.global_loss.item() == pytest.approx(ref_global, abs=1e-6)
    assert out.local_loss.item() == pytest.approx(ref_local, abs=1e-8)
    assert out.total.item() == pytest.approx(ref_global + 0.25 * ref_local, abs=1e-6)
    assert set(out.as_dict()) == {"total", "global", "local", "temperature"}


def test_alignment_loss_module_defaults_and_gradients(tiny_batch) -> None:
    Z, zm, E, em = tiny_batch
    cfg = AlignmentLossConfig()
    assert (cfg.init_temperature, cfg.match_temperature, cfg.local_temperature, cfg.local_weight) == (
        0.02, 0.05, 0.07, 0.25,
    )
    assert cfg.beta == pytest.approx(20.0)
    module = AlignmentLoss(cfg).double()
    c_l = torch.randn(3, 5, dtype=torch.float64, requires_grad=True)
    E = E.clone().requires_grad_(True)
    out = module(torch.randn(3, 5, dtype=torch.float64), c_l, Z, zm, E, em)
    out.total.backward()
    assert c_l.grad is not None and E.grad is not None and E.grad.abs().sum() > 0
    assert module.temperature.log_temperature.grad is not None
    assert [n for n, _ in module.named_parameters()] == ["temperature.log_temperature"]
    with pytest.raises(ValueError, match="init_temperature"):
        AlignmentLossConfig(init_temperature=-1.0)
