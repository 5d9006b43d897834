"""Success against training length: every snapshot of one stage III run, closed loop on the chosen splits.

    t3dp experiment curve --run runs/pill/policy_spec --task move_pill_bottle [--splits train dev] [--workers 2]

A stage III run with ``snapshot_steps`` (``PolicyStageConfig``) leaves ``RUN/snapshots/step<k>/bundle``: the
EMA weights at step k of that run. Each is evaluated on the splits (never ``heldout``: the curve is for choosing
a budget, and choices are made on training and dev specifications only). Writes ``OUT/curve.json`` and
``OUT/curve.png``. Note: a snapshot at step k of a run of K steps saw the learning-rate schedule of K steps
(cosine), so it approximates, not equals, a run of k steps.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

__all__ = ["CurveError", "snapshot_bundles", "training_curve"]


class CurveError(ValueError):
    """The run has no snapshots, or a split the curve must not read was asked for."""


def snapshot_bundles(run: str | Path) -> dict[int, Path]:
    """step -> bundle folder of a stage III run's snapshots, in step order."""
    found = {}
    for d in (Path(run) / "snapshots").glob("step*/bundle"):
        m = re.fullmatch(r"step(\d+)", d.parent.name)
        if m and (d / "bundle.json").is_file():
            found[int(m.group(1))] = d
    if not found:
        raise CurveError(f"{run}: no snapshots (train stage III with snapshot_steps)")
    return dict(sorted(found.items()))


def training_curve(run: str | Path, *, task: str, splits: tuple[str, ...] = ("train", "dev"), starts: int = 1, seed: int = 1000,
                   workers: int = 1, out: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Evaluate every snapshot of ``run`` on ``splits``; returns (and writes) the curve."""
    from t3dp_sim.evaluate import evaluate_bundle

    if "heldout" in splits:
        raise CurveError("the training curve chooses a budget: evaluate it on train/dev, never on held-out specifications")
    out = Path(out) if out is not None else Path(run)
    points = []
    for step, bundle in snapshot_bundles(run).items():
        point: dict[str, Any] = {"step": step, "bundle": str(bundle)}
        for split in splits:
            rep = evaluate_bundle(bundle, task=task, split=split, starts=starts, seed=seed, workers=workers, progress=progress)
            point[split] = {"success_rate": rep["success_rate"], "success_ci95": rep["success_ci95"],
                            "mean_final_error_cm": rep["mean_final_error_cm"], "episodes": rep["episodes"]}
        points.append(point)
    curve = {"run": str(run), "task": task, "splits": list(splits), "starts": starts, "seed": seed, "points": points}
    out.mkdir(parents=True, exist_ok=True)
    (out / "curve.json").write_text(json.dumps(curve, indent=2))
    _plot(curve, out / "curve.png")
    return curve


def _plot(curve: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120, layout="constrained")
    steps = [p["step"] for p in curve["points"]]
    for split in curve["splits"]:
        rate = [100 * p[split]["success_ci95"]["rate"] for p in curve["points"]]
        low = [100 * p[split]["success_ci95"]["low"] for p in curve["points"]]
        high = [100 * p[split]["success_ci95"]["high"] for p in curve["points"]]
        ax.plot(steps, rate, marker="o", label=split)
        ax.fill_between(steps, low, high, alpha=0.2)
    ax.set_xlabel("stage III step")
    ax.set_ylabel("success [%] (95 % interval)")
    ax.set_ylim(0, 100)
    ax.set_title(f"{curve['task']}: {Path(curve['run']).name}")
    ax.legend()
    fig.savefig(path)
    plt.close(fig)
