"""The unseen-specification experiment on the twin: DP3 (none) vs raw vs global (T2DA) vs fine (T3DP).

    t3dp experiment run --task move_pill_bottle [--seeds 0 1 2] [--budget recipe|cpu|cpu_long_stage1|cpu_all_demos|paper] [--out results/move_pill_bottle]

1. Demonstrations: the expert's demos of the 20 training specifications, :data:`DEMO_STARTS` (3) per
   specification from different object starts (``demo_starts=1``: one, start i, as the earlier tables) — made
   once, reused after (``OUT/data``). Held-out specifications get expert runs WITHOUT rendering only for the action
   probe (their instructions never reach training; ``OUT/data/<task>_probe<sources>.npz``, made once).
2. Stage I once (seed 0); for every seed and variant, stages II and III with the same frozen behaviour
   encoder, demos, splits and optimisation budget (``BUDGETS``; ``recipe`` by default, whose only per-variant
   option is that the box-encoded conditions of ``spec``, ``readout`` and ``slots`` are not blurred).
3. Closed-loop evaluation of every bundle on the 20 held-out specifications (and the 20 training ones).
4. Representation geometry (Spearman, kNN@3) of the held-out instructions for raw / global / fine, and the
   same-state action probe (state only / global / fine).
5. ``OUT/results.json``, ``OUT/results.md`` (mean +- std per variant), ``OUT/success.png`` and
   ``OUT/target_map.png`` (held-out targets coloured by the final error averaged over the seeds, per variant;
   a red ring marks a target reached in at least one seed, grey crosses are the training targets).
Nothing is tuned on held-out specifications: budgets and hyper-parameters are fixed in ``BUDGETS`` before.
"""

from __future__ import annotations

import json
import platform
from collections import Counter
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from t3dp_core.config import config_to_dict
from t3dp_core.data import DemoDataset
from t3dp_core.tasks import get_task
from t3dp_core.training.budgets import BUDGETS  # noqa: F401 - re-exported: results/*/run.py import it from here
from t3dp_core.training.common import read_loss_csv
from t3dp_core.training.pipeline import PipelineConfig

VARIANT_ORDER = ("none", "raw", "global", "fine", "soft", "fine_num", "global_num", "raw_num", "readout", "slots", "spec")
VARIANT_NAMES = {"none": "DP3 (none)", "raw": "raw language", "global": "global (T2DA)", "fine": "fine (T3DP)",
                 "soft": "soft (outcome targets)", "fine_num": "fine, numbers by value", "global_num": "global, numbers by value",
                 "raw_num": "raw, numbers by value", "readout": "outcome read-out",
                 "slots": "numeral read-out", "spec": "oracle (spec)"}
#: Paired held-out differences every table reports (a - b per specification, pooled over seeds).
PAIRED = (("fine", "global"), ("fine", "raw"), ("global", "raw"), ("soft", "fine"), ("fine_num", "fine"), ("fine_num", "global_num"),
          ("global_num", "raw_num"), ("readout", "raw_num"), ("slots", "readout"), ("spec", "readout"), ("spec", "fine"))
#: Evaluation seed of training seed k: EVAL_SEED_OFFSET + k, so no evaluation seed is a training seed.
EVAL_SEED_OFFSET = 1000

def _save_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, default=float))


def mean_std(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, float)
    return {"mean": float(a.mean()), "std": float(a.std()), "n": int(a.size)}


def stage2_losses(run: Path) -> dict[str, list[float]] | None:
    """First and last logged stage II training losses of a run (``{"global": [first, last], "local": [...]}``).

    None for the variants without stage II (``none``, ``raw``); ``local`` only for ``fine``.
    """
    path = run / "align" / "loss.csv"
    if not path.is_file():
        return None
    series = read_loss_csv(path, columns=("train_global", "train_local"))
    losses = {name: [values[0][1], values[-1][1]] for name, values in
              (("global", series["train_global"]), ("local", series["train_local"])) if values}
    return losses or None


#: Demonstrations per training specification, each from another object start: chosen on the dev split in
#: session 6 (move_pill_bottle oracle, 3000 stage III steps: dev success 23 % with 1 start, 60 % with 3; paired
#: difference +37 points [+20, +57]) and session 11 (5 starts with stage III 5000 steps at obs_stride 8, the
#: ``cpu_5demo`` budget: oracle 80.0 % against 63.3 % with 3 starts over two training seeds, paired +16.7
#: [+3.3, +30.0]; docs/results.md). Use it with ``--budget cpu_5demo`` (5/3 the steps: the same epochs).
DEMO_STARTS = 5


def demonstrations(task: str, out: Path, *, starts: int = DEMO_STARTS, progress: bool = True) -> DemoDataset:
    """The training demonstrations, ``starts`` per specification (made once, then reused; a dataset made with
    another number of starts is refused rather than silently reused)."""
    from t3dp_sim.demos import record_demos

    path = out / "data" / f"{task}_train.zarr"
    if path.exists():
        ds = DemoDataset(path)
        per_spec = set(Counter(e.spec_id for e in ds.episodes).values())
        if per_spec != {starts}:
            raise ValueError(f"{path} holds {sorted(per_spec)} demonstration(s) per specification, not {starts}: "
                             "use another --out, delete the dataset, or pass the starts it was made with")
        return ds
    return DemoDataset(record_demos(task, split="train", out=out / "data", bags=False, progress=progress, starts=starts)["dataset"])


def probe_data(task: str, *, sources: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Same-state probe samples from expert runs (no rendering) on the held-out specifications.

    For each source (a start configuration) every held-out specification is run; the state is taken at the
    first step where the experts' actions for different targets diverge (identical across specifications),
    the target is the action 8 steps later minus that state (the specification-dependent displacement).
    """
    from t3dp_sim.env import TwinEnv
    from t3dp_sim.experts import run_expert

    spec_task = get_task(task)
    specs = spec_task.splits()["heldout"]
    starts = spec_task.start_configurations(sources, seed=2) if spec_task.object_name else [None] * sources
    states, targets = [], []
    with TwinEnv(task, render=False) as env:
        for start in starts:
            runs = [run_expert(env, spec=s, start=start, seed=0) for s in specs]
            n = min(len(r) for r in runs)
            acts = np.stack([r.action[:n] for r in runs])
            spread = np.abs(acts - acts[:1]).max(axis=(0, 2))
            t = int(np.argmax(spread > 1e-6)) if np.any(spread > 1e-6) else 0
            t8 = min(t + 8, n - 1)
            states.append(np.stack([r.state[t] for r in runs]))
            targets.append(np.stack([r.action[t8] - r.state[t] for r in runs]))
    return np.stack(states), np.stack(targets)


def run_experiment(*, task: str, out: str | Path, seeds: tuple[int, ...] = (0,), variants: tuple[str, ...] = VARIANT_ORDER,
                   budget: str | PipelineConfig = "recipe", episodes: int | None = None, eval_train: bool = True,
                   starts: int = 1, workers: int = 1, max_steps: int | None = None, probe_steps: int = 1500,
                   probe_sources: int = 4, demo_starts: int = DEMO_STARTS, progress: bool = True) -> dict:
    """Run the experiment (see the module docstring); returns the summary written to ``OUT/results.json``.

    Args:
        task: task family; out: output folder (demos, stage I, ``runs/seed<k>/<variant>``, results).
        seeds: seeds of stages II-III and the evaluation; variants: those to compare.
        budget: a name of :data:`BUDGETS` or a :class:`PipelineConfig` (reported as ``custom``).
        episodes: evaluate only the first N specifications of each split (default all).
        eval_train: also evaluate on the training specifications (added to runs evaluated without it).
        starts: start configurations per specification in every evaluation (3 for the powered tables).
        workers: evaluation episodes run in this many processes at once (2 uses both cores here).
        max_steps: evaluation episode step limit (default the task's, as every table uses).
        probe_steps: optimiser steps of each action-probe fit (:func:`t3dp_core.analysis.probe.same_state_probe`).
        probe_sources: start configurations of the probe's expert runs (each runs every held-out specification).
        demo_starts: demonstrations per training specification (:data:`DEMO_STARTS`; 1 = the earlier tables).

    Every run is evaluated on the held-out, dev and (``eval_train``) training splits with evaluation seed
    ``EVAL_SEED_OFFSET + seed``; choices are made on dev, held-out is reported.

    Finished runs (``result.json``) and finished training (``trained.json``) are reused, so an interrupted
    call resumes, and a call with more seeds only runs the new ones.
    """
    from t3dp_core.analysis.geometry import condition_geometry
    from t3dp_core.analysis.probe import same_state_probe
    from t3dp_core.models.condition import TextConditioner, get_variant
    from t3dp_core.training.behavior import train_behavior
    from t3dp_core.training.budgets import UnknownBudgetError, get_budget
    from t3dp_core.training.pipeline import train_all
    from t3dp_sim.evaluate import evaluate_bundle

    out = Path(out)
    if probe_sources < 2:
        raise ValueError(f"probe_sources must be >= 2 (the probe trains and evaluates on disjoint sources), got {probe_sources}")
    if isinstance(budget, PipelineConfig):
        cfg, budget = budget, "custom"
    else:
        try:
            cfg = get_budget(str(budget))
        except UnknownBudgetError as exc:
            raise ValueError(f"{exc.args[0]}, or pass a PipelineConfig") from None
    t_start = time.time()
    dataset = demonstrations(task, out, starts=demo_starts, progress=progress)
    behavior = out / "behavior"
    if any(get_variant(v).needs_behavior for v in variants) and not (behavior / "best" / "model.safetensors").is_file():
        train_behavior(dataset=dataset, out=behavior, config=replace(cfg.behavior, seed=0), progress=progress)
    heldout = get_task(task).splits()["heldout"]
    instructions = [get_task(task).format_instruction(s) for s in heldout]
    probe_path = out / "data" / f"{task}_probe{probe_sources}.npz"  # expert runs, deterministic: made once
    if probe_path.is_file():
        with np.load(probe_path) as z:
            probe_states, probe_targets = z["states"], z["targets"]
    else:
        probe_states, probe_targets = probe_data(task, sources=probe_sources)
        probe_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = probe_path.with_name(probe_path.stem + ".partial.npz")
        np.savez(tmp, states=probe_states, targets=probe_targets)
        tmp.replace(probe_path)  # never a half-written cache
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    for seed in seeds:
        eval_seed = EVAL_SEED_OFFSET + seed

        def evaluate(bundle_path: str, split: str) -> dict:
            return evaluate_bundle(bundle_path, task=task, split=split, episodes=episodes, starts=starts, seed=eval_seed,
                                   workers=workers, max_steps=max_steps, progress=progress)

        for variant in variants:
            run = out / "runs" / f"seed{seed}" / variant
            result_path = run / "result.json"
            if result_path.is_file():
                record = json.loads(result_path.read_text())
                # runs before these keys: cpu, all specifications, one start, evaluated with the training seed
                made = (record.get("budget", "cpu"), record.get("episodes"), record.get("starts", 1), record.get("eval_seed", seed),
                        record.get("max_steps"))
                wanted = (budget, episodes, starts, eval_seed, max_steps)
                if made != wanted:
                    raise ValueError(f"{result_path} was made with (budget, episodes, starts, eval seed, max steps) {made}, not {wanted}: "
                                     "use another --out")
                added = False
                for split in ("dev",) + (("train",) if eval_train else ()):
                    if split not in record["eval"]:  # an earlier call ran without it
                        record["eval"][split] = evaluate(record["bundle"], split)
                        added = True
                if "stage2_loss" not in record:  # runs made before this key
                    record["stage2_loss"] = stage2_losses(run)
                    added = True
                if added:
                    _save_json(result_path, record)
                runs[variant].append(record)
                continue
            t0 = time.time()
            trained = run / "trained.json"
            if trained.is_file():  # training finished before (e.g. the evaluation was interrupted): reuse it
                pol = json.loads(trained.read_text())
            else:
                # the pipeline of `t3dp train all`, with the experiment's folders: the shared stage I made above
                trained_runs = train_all(dataset=dataset, out=run, config=cfg, variant=variant, seed=seed,
                                         behavior_dir=behavior, align_dir=run / "align", policy_dir=run / "policy",
                                         progress=progress)
                # the result's dict (its old keys included, e.g. best_val_loss): trained.json of earlier runs has those
                pol = trained_runs["policy"].to_dict()
                pol["train_seconds"] = round(time.time() - t0, 1)
                _save_json(trained, pol)
            train_s = pol["train_seconds"]
            ev = {split: evaluate(pol["bundle"], split) for split in ("heldout", "dev") + (("train",) if eval_train else ())}
            record: dict[str, Any] = {"seed": seed, "variant": variant, "budget": budget, "episodes": episodes,
                                      "starts": starts, "eval_seed": eval_seed, "max_steps": max_steps,
                                      "train_seconds": round(train_s, 1), "eval": ev,
                                      "policy_val_loss": pol["best_val_loss"], "bundle": pol["bundle"],
                                      "stage2_loss": stage2_losses(run)}
            if variant != "none":
                cond = TextConditioner.load(run / "align" / "best")
                record["geometry"] = condition_geometry(cond.embed, task=task, split="heldout")
                record["probe_condition"] = np.stack([cond.embed(i) for i in instructions]).tolist()
            _save_json(result_path, record)
            runs[variant].append(record)
    probe_conditions: dict[str, np.ndarray | None] = {"state_only": None}
    for variant in (v for v in VARIANT_ORDER if v != "none"):  # every variant with a condition
        if runs.get(variant):
            probe_conditions[variant] = np.asarray(runs[variant][0]["probe_condition"])
    probe = same_state_probe(probe_states, probe_targets, probe_conditions, steps=probe_steps)
    probe_unseen = same_state_probe(probe_states, probe_targets, probe_conditions, spec_folds=4, steps=probe_steps)
    summary = summarise(task=task, runs=runs, probe=probe, budget=budget, seeds=seeds, cfg=cfg, wall_s=time.time() - t_start)
    summary["starts"] = starts
    summary["action_probe_mae_unseen_specs"] = probe_unseen
    _save_json(out / "results.json", summary)
    (out / "results.md").write_text(markdown_table(summary))
    plot_results(summary, out, task=task)
    return summary


def summarise(*, task: str, runs: dict[str, list[dict]], probe: dict, budget: str, seeds, cfg: PipelineConfig, wall_s: float) -> dict:
    from t3dp_core.analysis.stats import paired_difference, success_interval

    variants: dict[str, Any] = {}
    for variant, records in runs.items():
        if not records:
            continue
        entry: dict[str, Any] = {}
        for split in ("heldout", "dev", "train"):
            evs = [r["eval"][split] for r in records if split in r["eval"]]
            if evs:
                entry[split] = {
                    "success_rate": mean_std([e["success_rate"] for e in evs]),
                    # every episode of every seed, resampled by specification (t3dp_core.analysis.stats)
                    "success_ci95": success_interval([ep for e in evs for ep in e["per_spec"]]),
                    # what the episodes came to (t3dp_sim.env.TwinEnv.outcome), all seeds pooled
                    "outcomes": dict(Counter(ep.get("outcome", "unknown") for e in evs for ep in e["per_spec"]).most_common()),
                    "final_error_cm": mean_std([e["mean_final_error_cm"] for e in evs]),
                    "episode_length": mean_std([e["mean_episode_length"] for e in evs]),
                    "per_spec": [e["per_spec"] for e in evs],
                }
        geo = [r["geometry"] for r in records if "geometry" in r]
        if geo:
            entry["geometry"] = {"spearman": mean_std([g["spearman"] for g in geo]), "knn@3": mean_std([g["knn@3"] for g in geo])}
            if all("readout_cm" in g for g in geo):
                entry["geometry"]["readout_cm"] = mean_std([g["readout_cm"] for g in geo])
        s2 = [r["stage2_loss"] for r in records if r.get("stage2_loss")]
        if s2:
            entry["stage2_loss"] = {k: {"first": mean_std([x[k][0] for x in s2]), "last": mean_std([x[k][1] for x in s2])}
                                    for k in s2[0]}
        entry["train_seconds"] = mean_std([r["train_seconds"] for r in records])
        variants[variant] = entry
    paired: dict[str, dict] = {}
    for split in ("heldout", "dev"):
        for a, b in PAIRED:
            if split in variants.get(a, {}) and split in variants.get(b, {}):
                pa = [ep for per in variants[a][split]["per_spec"] for ep in per]
                pb = [ep for per in variants[b][split]["per_spec"] for ep in per]
                paired.setdefault(split, {})[f"{a}-{b}"] = paired_difference(pa, pb)
    return {
        "task": task,
        "budget": budget,
        "budget_config": config_to_dict(cfg),
        "seeds": list(seeds),
        "variants": variants,
        "paired_differences": paired,
        "action_probe_mae": probe,
        "machine": f"{platform.node()} {platform.machine()} ({platform.processor() or 'cpu'})",
        "wall_seconds_this_call": round(wall_s, 1),
    }


def markdown_table(summary: dict) -> str:
    lines = [f"# {summary['task']}: held-out specification success (budget {summary['budget']}, seeds {summary['seeds']}, "
             f"{summary.get('starts', 1)} start(s) per specification)", "",
             "Success: mean ± std over seeds, then [95 % interval] over specifications (all seeds' episodes pooled, bootstrap "
             "by specification). The oracle reads the numbers from the instruction: its row is the ceiling the policy "
             "reaches when the condition is exact and smooth. Read-out: the held-out target read back from the condition "
             "by a ridge fit on the training instructions (t3dp_core.analysis.geometry), mean error.", "",
             "| variant | held-out success | held-out error [cm] | dev success | train success | Spearman | kNN@3 | read-out [cm] |",
             "|---|---|---|---|---|---|---|---|"]

    def fmt(m, scale=1.0, d=1):
        return f"{m['mean'] * scale:.{d}f} ± {m['std'] * scale:.{d}f}"

    def rate(e: dict, split: str) -> str:
        if split not in e:
            return "-"
        ci = e[split].get("success_ci95")
        return fmt(e[split]["success_rate"], 100) + " %" + (f" [{ci['low'] * 100:.0f}, {ci['high'] * 100:.0f}]" if ci else "")

    for v in VARIANT_ORDER:
        e = summary["variants"].get(v)
        if e is None:
            continue
        geo = e.get("geometry")
        lines.append(f"| {VARIANT_NAMES[v]} | {rate(e, 'heldout')} | {fmt(e['heldout']['final_error_cm'])} | {rate(e, 'dev')} | "
                     f"{rate(e, 'train')} | {fmt(geo['spearman'], d=3) if geo else '-'} | {fmt(geo['knn@3'], d=3) if geo else '-'} | "
                     f"{fmt(geo['readout_cm'], d=2) if geo and 'readout_cm' in geo else '-'} |")
    modes = [f"{VARIANT_NAMES[v]}: " + ", ".join(f"{k} {n}" for k, n in summary["variants"][v]["heldout"]["outcomes"].items())
             for v in VARIANT_ORDER if "outcomes" in summary["variants"].get(v, {}).get("heldout", {})]
    if modes:
        lines += ["", "What the held-out episodes came to (all seeds; t3dp_sim.env.TwinEnv.outcome): " + "; ".join(modes) + "."]
    paired = summary.get("paired_differences", {})
    if paired:
        lines += ["", "Paired differences in success, a - b per specification (percentage points, [95 % interval]; "
                  "* = the interval excludes 0):", "", "| a - b | held-out | dev |", "|---|---|---|"]
        for key in dict.fromkeys(k for split in paired.values() for k in split):
            cells = []
            for split in ("heldout", "dev"):
                d = paired.get(split, {}).get(key)
                cells.append(f"{d['diff'] * 100:+.1f} [{d['low'] * 100:+.1f}, {d['high'] * 100:+.1f}]{' *' if d['significant'] else ''}"
                             if d else "-")
            lines.append(f"| {key} | {cells[0]} | {cells[1]} |")
    lines += ["", f"Same-state action probe on seed {summary['seeds'][0]}'s encoders, MAE of the 8-step action displacement (lower is",
              "better); folds over source trajectories (the paper's protocol), and over sources AND specifications",
              "(conditions unseen by the probe):", "",
              "| condition | MAE, disjoint sources | MAE, disjoint sources and specifications |", "|---|---|---|"]
    unseen = summary.get("action_probe_mae_unseen_specs", {})

    def cell(r: dict | None) -> str:
        return f"{r['mae']:.4f} ± {r['mae_std']:.4f}" if r else "-"

    for name, r in summary["action_probe_mae"].items():
        lines.append(f"| {name} | {cell(r)} | {cell(unseen.get(name))} |")
    stage2 = [f"{v}: " + ", ".join(f"{k} {d['first']['mean']:.2f} -> {d['last']['mean']:.2f}" for k, d in e["stage2_loss"].items())
              for v, e in summary["variants"].items() if "stage2_loss" in e]
    if stage2:
        lines += ["", "Stage II training loss, first -> last logged (mean over seeds): " + "; ".join(stage2) + "."]
    seconds = ", ".join(f"{v} {e['train_seconds']['mean']:.0f}" for v, e in summary["variants"].items())
    lines += ["", f"Machine: {summary['machine']}; training seconds per variant and seed: {seconds}."]
    return "\n".join(lines) + "\n"


def plot_results(summary: dict, out: Path, *, task: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vs = [v for v in VARIANT_ORDER if v in summary["variants"]]
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120, layout="constrained")
    x = np.arange(len(vs))
    bar_groups = [("heldout", "held-out", 0.0, None), ("train", "train (reference)", 0.4, "//")]
    shown = [g for g in bar_groups if all(g[0] in summary["variants"][v] for v in vs)]
    width = 0.8 / len(shown)
    palette = {"none": "0.6", "raw": "tab:gray", "global": "tab:blue", "fine": "tab:orange", "soft": "tab:red", "fine_num": "tab:purple",
               "global_num": "tab:cyan", "raw_num": "tab:olive", "readout": "tab:brown", "slots": "tab:pink",
               "spec": "tab:green"}
    colours = [palette[v] for v in vs]
    for k, (split, label, alpha_drop, hatch) in enumerate(shown):
        means = [summary["variants"][v][split]["success_rate"]["mean"] * 100 for v in vs]
        stds = [summary["variants"][v][split]["success_rate"]["std"] * 100 for v in vs]
        ax.bar(x + (k - (len(shown) - 1) / 2) * width, means, width, yerr=stds, color=colours, alpha=1.0 - alpha_drop,
               hatch=hatch, edgecolor="k" if hatch else None, capsize=3, label=label)
    ax.set_xticks(x, vs)
    ax.set_ylabel("success [%]")
    ax.set_ylim(0, 100)
    ax.set_title(f"{task} ({len(summary['seeds'])} seed(s), mean ± std)")
    if len(shown) > 1:
        ax.legend(fontsize=8)
    fig.savefig(out / "success.png")
    plt.close(fig)
    splits = get_task(task).splits()
    specs = splits["heldout"]
    fig, axes = plt.subplots(1, len(vs), figsize=(2.6 * len(vs) + 1.0, 3.0), dpi=120, squeeze=False, layout="constrained")
    for ax, v in zip(axes[0], vs):
        per_seed = summary["variants"][v]["heldout"]["per_spec"]
        n = min(len(p) for p in per_seed)
        err = np.mean([[p["final_error_cm"] for p in per[:n]] for per in per_seed], axis=0)
        wins = np.mean([[p["success"] for p in per[:n]] for per in per_seed], axis=0)
        ax.scatter(splits["train"][:, 1] * 100, splits["train"][:, 0] * 100, marker="+", c="0.7", s=25, label="train")
        sc = ax.scatter(specs[:n, 1] * 100, specs[:n, 0] * 100, c=err, cmap="viridis_r", vmin=0, vmax=15, s=45,
                        edgecolors=["tab:red" if w > 0 else "none" for w in wins], linewidths=1.5)
        ax.set_title(f"{v}: {100 * wins.mean():.0f} %")
        ax.invert_xaxis()
        ax.set_xlabel("y [cm]")
        ax.set_aspect("equal")
    axes[0][0].set_ylabel("x [cm]")
    fig.colorbar(sc, ax=axes[0].tolist(), shrink=0.8,
                 label=f"final error [cm], mean of {len(summary['seeds'])} seed(s)\nred ring: success in >= 1 seed")
    fig.savefig(out / "target_map.png")
    plt.close(fig)
