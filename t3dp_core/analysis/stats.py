"""Success rates with 95 % intervals, and paired per-specification differences between two conditions.

    rate = success_interval(per_spec)                 # {"rate", "low", "high", "specs", "episodes"}
    diff = paired_difference(per_spec_a, per_spec_b)  # a - b, paired by specification

Episodes of the same specification are not independent (same target, similar starts), so the unit of
resampling is the **specification**: each specification's success fraction (over its starts and seeds) is one
value, and the interval is a percentile bootstrap over specifications (``scipy.stats.bootstrap``, 10,000
resamples, fixed seed). A paired difference resamples the per-specification differences a_i - b_i, so a
specification that is hard for both conditions does not widen the interval. ``per_spec`` is the list of episode
records of :func:`t3dp_sim.evaluate.evaluate_bundle` (any records with ``spec_id`` and ``success``), possibly
pooled over several seeds.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from scipy.stats import bootstrap

__all__ = ["per_spec_rates", "success_interval", "paired_difference"]

_RESAMPLES = 10_000


def per_spec_rates(episodes: Iterable[Mapping[str, Any]]) -> dict[int, float]:
    """specification id -> success fraction over its episodes."""
    wins: dict[int, list[bool]] = {}
    for e in episodes:
        wins.setdefault(int(e["spec_id"]), []).append(bool(e["success"]))
    if not wins:
        raise ValueError("no episodes")
    return {k: float(np.mean(v)) for k, v in sorted(wins.items())}


def _interval(values: np.ndarray, *, confidence: float, seed: int) -> tuple[float, float]:
    if values.size < 2 or np.all(values == values[0]):
        return float(values.mean()), float(values.mean())  # no spread to resample
    res = bootstrap((values,), np.mean, confidence_level=confidence, n_resamples=_RESAMPLES, method="percentile",
                    random_state=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def success_interval(episodes: Iterable[Mapping[str, Any]], *, confidence: float = 0.95, seed: int = 0) -> dict[str, float | int]:
    """Mean success over specifications (each weighted equally) with its bootstrap interval."""
    episodes = list(episodes)
    rates = np.asarray(list(per_spec_rates(episodes).values()))
    low, high = _interval(rates, confidence=confidence, seed=seed)
    return {"rate": float(rates.mean()), "low": low, "high": high, "specs": int(rates.size), "episodes": len(episodes)}


def paired_difference(a: Iterable[Mapping[str, Any]], b: Iterable[Mapping[str, Any]], *, confidence: float = 0.95,
                      seed: int = 0) -> dict[str, float | int | bool]:
    """Success of ``a`` minus ``b``, paired per specification; ``significant`` when the interval excludes 0."""
    ra, rb = per_spec_rates(a), per_spec_rates(b)
    if set(ra) != set(rb):
        raise ValueError(f"paired_difference: the two conditions cover different specifications "
                         f"({sorted(set(ra) ^ set(rb))} in only one)")
    d = np.asarray([ra[k] - rb[k] for k in ra])
    low, high = _interval(d, confidence=confidence, seed=seed)
    return {"diff": float(d.mean()), "low": low, "high": high, "specs": int(d.size),
            "significant": bool(low > 0 or high < 0)}
