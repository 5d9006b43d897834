"""The outcome read-out of the ``readout`` variant: a ridge fit recovers a linear map, the encoding spans the
training range, and it round-trips through safetensors."""

from __future__ import annotations

import numpy as np
import pytest

from t3dp_core.models.readout import MIN_RANGE_M, OUTCOME_TILE, OutcomeReadout


def test_the_readout_recovers_a_linear_map_encodes_the_training_range_and_round_trips() -> None:
    rng = np.random.default_rng(0)
    features = rng.normal(size=(40, 12))
    truth = rng.normal(scale=0.05, size=(3, 12))
    outcomes = features @ truth.T + np.array([0.27, 0.0, 0.06])
    outcomes[:, 2] = 0.06 + 1e-4 * rng.normal(size=40)  # a dimension the demonstrations barely vary
    readout, alpha = OutcomeReadout.fit(features, outcomes)
    unseen = rng.normal(size=(5, 12))
    np.testing.assert_allclose(readout.predict(unseen)[:, :2], (unseen @ truth.T)[:, :2] + [0.27, 0.0], atol=2e-3)
    assert alpha > 0 and readout.cond_dim == 3 * OUTCOME_TILE
    assert readout.high[2] - readout.low[2] == pytest.approx(MIN_RANGE_M)  # not blown up to [-1, 1]
    cond = np.stack([readout.condition(f) for f in features])
    assert cond.shape == (40, 3 * OUTCOME_TILE) and cond.dtype == np.float32
    assert -1.0 < cond[:, 0].min() < -0.7 and 0.7 < cond[:, 0].max() < 1.0  # the training range with its margin
    np.testing.assert_array_equal(cond[:, 0], cond[:, 3])  # tiled
    again = OutcomeReadout.from_state_dict(readout.state_dict())
    np.testing.assert_array_equal(again.condition(unseen[0]), readout.condition(unseen[0]))
    with pytest.raises(ValueError, match="lacks"):
        OutcomeReadout.from_state_dict({})
    with pytest.raises(ValueError, match=">= 3 matching rows"):
        OutcomeReadout.fit(features[:2], outcomes[:2])
    with pytest.raises(ValueError, match="high not above low"):
        OutcomeReadout(readout.weight, readout.bias, readout.high, readout.low)
