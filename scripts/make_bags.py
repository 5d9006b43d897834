#!/usr/bin/env python
"""Regenerate the small committed bags under ``bags/`` from the twin (deterministic: fixed specs, starts, seeds).

    .venv/bin/python scripts/make_bags.py [--out bags] [--force]

Each bag is one expert episode recorded by :func:`t3dp_sim.demos.record_episode` with the real robot's topics
(see ``bags/README.md``), at the ``212x120`` depth profile (the D435i's native 424x240 depth mode through
realsense-ros' decimation filter, magnitude 2: 0.5 MB per cloud instead of 6.1 MB at 640x480) with the D435i
noise model:

* ``reach_train_000``: the whole reach episode of training specification 0 (successful);
* ``move_pill_bottle_train_000_first2s``: the first 2.0 s (20 frames) of the move_pill_bottle episode of
  training specification 0 from start configuration 0 (truncated: the approach and the descent).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class BagSpec:
    """One committed bag: the task, training specification index, frames kept (None: the whole episode)."""

    name: str
    task: str
    spec_id: int
    max_frames: int | None


BAGS = (
    BagSpec("reach_train_000", "reach", 0, None),
    BagSpec("move_pill_bottle_train_000_first2s", "move_pill_bottle", 0, 20),
)
PROFILE = "212x120"
SEED = 0


def make_bags(out: Path, *, force: bool = False) -> list[dict]:
    """Write every bag of :data:`BAGS` under ``out``; returns their ``bag_info`` dicts."""
    from t3dp_core.bags import bag_info
    from t3dp_sim.camera import DepthNoise
    from t3dp_sim.demos import make_env, record_episode, split_jobs

    out.mkdir(parents=True, exist_ok=True)
    infos = []
    for spec in BAGS:
        path = out / spec.name
        if path.exists():
            if not force:
                raise SystemExit(f"{path} exists; pass --force to regenerate it")
            shutil.rmtree(path)
        job = split_jobs(spec.task, "train")[spec.spec_id]
        with make_env(spec.task, profile=PROFILE, noise=DepthNoise(), seed=SEED) as env:
            rec, _ = record_episode(env, spec=job.spec, start=job.start, seed=SEED + job.spec_id, split="train",
                                    spec_id=job.spec_id, bag=path, max_frames=spec.max_frames)
        info = bag_info(path)
        info["path"] = str(path.relative_to(out.parent)) if out.parent in path.parents else str(path)
        info["frames"] = len(rec)
        info["success"] = rec.success
        info["size_mb"] = round(sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6, 2)
        infos.append(info)
    return infos


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--out", type=Path, default=REPO / "bags", help="output folder (default: the repo's bags/)")
    parser.add_argument("--force", action="store_true", help="replace existing bags")
    args = parser.parse_args(argv)
    for info in make_bags(args.out, force=args.force):
        print(json.dumps(info))
    return 0


if __name__ == "__main__":
    sys.exit(main())
