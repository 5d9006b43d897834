"""python table.py [--markdown]: every move_pill_bottle variant at the state-floor recipe, per training seed and
pooled over the seeds it has, dev and held-out, with 95 % intervals; then the paired differences the docs report
(pooled over the seeds both sides have; each specification's success over its 3 starts x the seeds, bootstrap
over specifications: t3dp_core.analysis.stats). Run from this folder; it reads the sessions' result files."""
import json
import sys
from pathlib import Path

from t3dp_core.analysis.stats import paired_difference, success_interval

HERE = Path(__file__).resolve().parent
R = HERE.parent
#: variant -> seed -> file stem (``<stem>_dev.json`` / ``<stem>_heldout.json``)
RUNS = {
    "oracle (spec)": {0: R / "move_pill_bottle_session17/spec_s0_floor", 1: R / "move_pill_bottle_session16/spec_s1_floor",
                      2: HERE / "spec_s2_floor"},
    "fine_num": {0: R / "move_pill_bottle_session17/num_s0_floor", 1: R / "move_pill_bottle_session15/floor_s1",
                 2: HERE / "num_s2_floor"},
    "global_num": {1: R / "move_pill_bottle_session17/gnum_s1_floor", 0: HERE / "gnum_s0_floor"},
    "fine (T3DP)": {0: R / "move_pill_bottle_session17/f600_s0_floor", 1: R / "move_pill_bottle_session16/f600_s1_floor",
                    2: HERE / "f600_s2_floor"},
    "global (T2DA)": {0: HERE / "glob_s0_floor", 1: R / "move_pill_bottle_session16/global_s1_floor"},
    "raw": {0: HERE / "raw_s0_floor", 1: R / "move_pill_bottle_session16/raw_s1_floor"},
}
PAIRS = [("oracle (spec)", "fine_num"), ("fine_num", "fine (T3DP)"), ("fine_num", "global (T2DA)"), ("fine_num", "global_num"),
         ("global_num", "global (T2DA)"), ("fine (T3DP)", "global (T2DA)"), ("global (T2DA)", "raw")]


def episodes(stem: Path, split: str) -> list | None:
    path = Path(f"{stem}_{split}.json")
    return json.loads(path.read_text())["per_spec"] if path.is_file() else None


def have(variant: str, split: str) -> dict[int, list]:
    return {s: e for s, stem in sorted(RUNS[variant].items()) if (e := episodes(stem, split)) is not None}


def pct(iv: dict) -> str:
    return f"{100 * iv['rate']:.1f} % [{100 * iv['low']:.1f}, {100 * iv['high']:.1f}]"


def main() -> None:
    out = {"variants": {}, "pairs": {}}
    rows = ["| variant | seeds | dev, per seed | dev, pooled | held-out, per seed | held-out, pooled |", "|---|---|---|---|---|---|"]
    for variant in RUNS:
        cells, rec = [], {}
        for split in ("dev", "heldout"):
            runs = have(variant, split)
            per_seed = {s: success_interval(e) for s, e in runs.items()}
            pooled = success_interval([x for e in runs.values() for x in e]) if runs else None
            rec[split] = {"per_seed": per_seed, "pooled": pooled}
            cells += [" / ".join(f"s{s} {100 * iv['rate']:.1f}" for s, iv in per_seed.items()) or "-",
                      pct(pooled) if pooled else "-"]
        seeds = sorted(set(have(variant, "heldout")) | set(have(variant, "dev")))
        rows.append(f"| {variant} | {', '.join(map(str, seeds))} | " + " | ".join(cells) + " |")
        out["variants"][variant] = rec
    rows += ["", "| A - B (paired per specification, pooled over the seeds both have) | dev | held-out |", "|---|---|---|"]
    for a, b in PAIRS:
        cells, rec = [], {}
        for split in ("dev", "heldout"):
            ra, rb = have(a, split), have(b, split)
            common = sorted(set(ra) & set(rb))
            if not common:
                cells.append("-")
                continue
            d = paired_difference([x for s in common for x in ra[s]], [x for s in common for x in rb[s]])
            rec[split] = {"seeds": common, **d}
            cells.append(f"{100 * d['diff']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}] (seeds {', '.join(map(str, common))})")
        rows.append(f"| {a} - {b} | " + " | ".join(cells) + " |")
        out["pairs"][f"{a} - {b}"] = rec
    if "--markdown" in sys.argv:
        print("\n".join(rows))
    else:
        print(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
