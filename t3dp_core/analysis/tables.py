"""Results tables over training seeds: success per variant (per seed and pooled) and paired differences.

    rows, data = seed_table(runs, pairs)      # runs: variant -> seed -> file stem; pairs: (A, B) variants
    print_seed_table(runs, pairs, markdown=True)   # what a results/*/table.py prints (JSON without markdown)
    by_nearest_training_target(episodes, train_specs, radius_m=0.025)   # interpolation vs retrieval
    nearest_rows(runs, task="reach")          # its markdown table for every run's held-out file
    ranking(runs, ["none", "raw", "global", "fine"])   # does pooled held-out success rise along that order?

A stem names two evaluation files, ``<stem>_dev.json`` and ``<stem>_heldout.json`` (``t3dp sim eval --json``);
a missing file is a seed that split does not have. Success carries its 95 % interval, a difference is paired per
specification and pooled over the seeds both variants have (:mod:`t3dp_core.analysis.stats`: each
specification's success over its starts x seeds, bootstrap over specifications). The ``results/*/table.py``
scripts name their runs and call :func:`print_seed_table`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from t3dp_core.analysis.stats import paired_difference, success_interval

__all__ = ["SPLITS", "by_nearest_training_target", "episodes", "nearest_rows", "print_seed_table", "ranking", "seed_table"]

SPLITS = ("dev", "heldout")


def episodes(stem: str | Path, split: str) -> list | None:
    """``per_spec`` of ``<stem>_<split>.json``, None when that file does not exist."""
    path = Path(f"{stem}_{split}.json")
    return json.loads(path.read_text())["per_spec"] if path.is_file() else None


def _have(runs: Mapping[str, Mapping[int, str | Path]], variant: str, split: str) -> dict[int, list]:
    return {s: e for s, stem in sorted(runs[variant].items()) if (e := episodes(stem, split)) is not None}


def _pct(iv: Mapping[str, float]) -> str:
    return f"{100 * iv['rate']:.1f} % [{100 * iv['low']:.1f}, {100 * iv['high']:.1f}]"


def seed_table(runs: Mapping[str, Mapping[int, str | Path]], pairs: Sequence[tuple[str, str]]
               ) -> tuple[list[str], dict[str, Any]]:
    """Markdown rows (a variant table, then a difference table) and the same numbers as a dict."""
    out: dict[str, Any] = {"variants": {}, "pairs": {}}
    rows = ["| variant | seeds | dev, per seed | dev, pooled | held-out, per seed | held-out, pooled |",
            "|---|---|---|---|---|---|"]
    for variant in runs:
        cells, rec = [], {}
        for split in SPLITS:
            have = _have(runs, variant, split)
            per_seed = {s: success_interval(e) for s, e in have.items()}
            pooled = success_interval([x for e in have.values() for x in e]) if have else None
            rec[split] = {"per_seed": per_seed, "pooled": pooled}
            cells += [" / ".join(f"s{s} {100 * iv['rate']:.1f}" for s, iv in per_seed.items()) or "-",
                      _pct(pooled) if pooled else "-"]
        seeds = sorted(set(_have(runs, variant, "heldout")) | set(_have(runs, variant, "dev")))
        rows.append(f"| {variant} | {', '.join(map(str, seeds))} | " + " | ".join(cells) + " |")
        out["variants"][variant] = rec
    rows += ["", "| A - B (paired per specification, pooled over the seeds both have) | dev | held-out |", "|---|---|---|"]
    for a, b in pairs:
        cells, rec = [], {}
        for split in SPLITS:
            ra, rb = _have(runs, a, split), _have(runs, b, split)
            common = sorted(set(ra) & set(rb))
            if not common:
                cells.append("-")
                continue
            d = paired_difference([x for s in common for x in ra[s]], [x for s in common for x in rb[s]])
            rec[split] = {"seeds": common, **d}
            cells.append(f"{100 * d['diff']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}] "
                         f"(seeds {', '.join(map(str, common))})")
        rows.append(f"| {a} - {b} | " + " | ".join(cells) + " |")
        out["pairs"][f"{a} - {b}"] = rec
    return rows, out


def print_seed_table(runs: Mapping[str, Mapping[int, str | Path]], pairs: Sequence[tuple[str, str]], *,
                     markdown: bool) -> None:
    """Print :func:`seed_table`'s markdown rows, or its numbers as indented JSON."""
    rows, out = seed_table(runs, pairs)
    print("\n".join(rows) if markdown else json.dumps(out, indent=1, default=float))


def by_nearest_training_target(episodes: Sequence[Mapping[str, Any]], train_specs: np.ndarray, *, radius_m: float
                               ) -> dict[str, dict[str, Any]]:
    """Success of the episodes whose target lies within ``radius_m`` [m] of a training target (``"near"``: going to
    the nearest trained behaviour already succeeds) and of the rest (``"far"``: only interpolation succeeds).

    ``episodes``: ``per_spec`` of an evaluation (each with ``spec`` [m] and ``success``); ``train_specs`` (N, d) [m].
    Each part: ``episodes``, ``specs`` (distinct specifications) and ``success`` (a fraction; None when empty). The
    success threshold of the task is the natural radius: a policy that only retrieves its training behaviours
    succeeds near and fails far; one that interpolates succeeds in both."""
    if not radius_m > 0:
        raise ValueError(f"radius_m must be > 0, got {radius_m}")
    train = np.asarray(train_specs, float)
    if train.ndim != 2 or train.shape[0] == 0:
        raise ValueError(f"train_specs must be (N, d) with N >= 1, got shape {train.shape}")
    out: dict[str, dict[str, Any]] = {}
    parts: dict[str, list[Mapping[str, Any]]] = {"near": [], "far": []}
    for e in episodes:
        spec = np.asarray(e["spec"], float)
        if spec.shape != train.shape[1:]:
            raise ValueError(f"episode spec {list(spec)} has {spec.size} values, the training targets {train.shape[1]}")
        parts["near" if np.linalg.norm(train - spec, axis=1).min() <= radius_m else "far"].append(e)
    for name, eps in parts.items():
        out[name] = {"episodes": len(eps), "specs": len({tuple(e["spec"]) for e in eps}),
                     "success": float(np.mean([bool(e["success"]) for e in eps])) if eps else None}
    return out


def nearest_rows(runs: Mapping[str, Mapping[int, str | Path]], *, task: str) -> list[str]:
    """Markdown rows of :func:`by_nearest_training_target` for every run's held-out file (a run without one is
    skipped), the radius the task's success threshold and the training targets its train split."""
    from t3dp_core.tasks import get_task

    spec = get_task(task)
    train = spec.splits()["train"]
    rows = [f"| held out | within {100 * spec.success_threshold:g} cm of a training target | farther |", "|---|---|---|"]
    for variant, seeds in runs.items():
        for seed, stem in seeds.items():
            if (eps := episodes(stem, "heldout")) is not None:
                parts = by_nearest_training_target(eps, train, radius_m=spec.success_threshold)
                cells = [f"{100 * parts[k]['success']:.1f} % of {parts[k]['episodes']}" if parts[k]["episodes"] else "-"
                         for k in ("near", "far")]
                rows.append(f"| {variant}, seed {seed} | " + " | ".join(cells) + " |")
    return rows


def ranking(runs: Mapping[str, Mapping[int, str | Path]], order: Sequence[str], *, split: str = "heldout"
            ) -> dict[str, Any]:
    """Whether pooled ``split`` success rises strictly along ``order`` (e.g. the paper's none < raw < global <
    fine), read off the point estimates: ``{"rates": {variant: rate or None}, "holds": bool | None, "broken_at":
    [(A, B), ...], "line": "none 5.0 < raw 33.3 < global 40.0 > fine 25.0"}``. ``holds`` is False when a step
    between two measured neighbours falls or ties, else None when a variant has no ``split`` file. Point
    estimates only: whether a step is significant is the paired table's question."""
    if len(order) < 2 or any(v not in runs for v in order):
        raise ValueError(f"ranking: order must name >= 2 of the runs' variants {list(runs)}, got {list(order)}")
    rates: dict[str, float | None] = {}
    for variant in order:
        have = _have(runs, variant, split)
        rates[variant] = success_interval([x for e in have.values() for x in e])["rate"] if have else None
    broken, line = [], order[0] + (f" {100 * rates[order[0]]:.1f}" if rates[order[0]] is not None else " -")
    for a, b in zip(order, order[1:]):
        ra, rb = rates[a], rates[b]
        sign = "?" if ra is None or rb is None else "<" if rb > ra else ">" if rb < ra else "="
        if sign in "=>":
            broken.append((a, b))
        line += f" {sign} {b}" + (f" {100 * rb:.1f}" if rb is not None else " -")
    holds = False if broken else None if any(r is None for r in rates.values()) else True
    return {"rates": rates, "holds": holds, "broken_at": broken, "line": line}
