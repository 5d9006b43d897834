"""Which joint state reproduces the graph's second chunk (session 15's state-pairing finding).

    python cmp4.py --bag outputs/demo/bag_1 --bundle bundles/move_pill_bottle_fine_num [--spec 0]

Reads the demo bag's chunks, joint states and policy points, recomputes the second chunk offline from the bag's
own points with the joint state of each tick around the cloud's stamp, and prints how far each is from the chunk
the graph published [rad]; then the change each single joint's difference makes. On session 15's bag (before the
pairing fix) the state 20 ms after the cloud reproduced the graph to 0.0, and joint4 alone moved the chunk 0.25 rad.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from t3dp_core.bags.io import read_messages
from t3dp_core.bundle import PolicyBundle
from t3dp_core.deploy.planner import PlannerConfig, chunk_rows, consistency_guide
from t3dp_core.observation import Observation
from t3dp_core.tasks import get_task

PERIOD_NS = 100_000_000


def stamp(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--bag", required=True)
    p.add_argument("--bundle", required=True)
    p.add_argument("--spec", type=int, default=0)
    a = p.parse_args()
    torch.set_num_threads(1)
    chunks, states, points = [], {}, {}
    for topic, _, msg in read_messages(a.bag, topics=("/t3dp/action_chunk", "/joint_states_single", "/t3dp/points")):
        if topic == "/t3dp/action_chunk":
            chunks.append((stamp(msg), np.array([pt.positions for pt in msg.points])))
        elif topic == "/joint_states_single":
            states[stamp(msg)] = np.array(msg.position)
        else:
            points[stamp(msg)] = np.frombuffer(bytes(msg.data), np.float32).reshape(msg.width * msg.height, -1)[:, :3].copy()
    (t0, first), (t1, second) = chunks[0], chunks[1]
    b = PolicyBundle.load(a.bundle)
    task = get_task(b.meta["task"])
    cond = b.condition(task.format_instruction(task.splits()["heldout"][a.spec]))
    o0 = Observation(points=points[t0], state=states[t0], stamp_ns=0, state_stamp_ns=0)
    seq0 = b.predict([o0, o0], cond, seed=0)
    print("first chunk recomputed, max |diff| [rad]:", float(np.abs(chunk_rows(seq0, n_obs_steps=2) - first).max()))
    cfg = PlannerConfig()
    guide = consistency_guide(seq0, t0, t1, period_ns=PERIOD_NS, n_obs_steps=2, lead=1, strength=cfg.consistency,
                              on=cfg.consistency_on)

    def chunk(state: np.ndarray) -> np.ndarray:
        o1 = Observation(points=points[t1], state=state, stamp_ns=t1 - t0, state_stamp_ns=t1 - t0)
        return chunk_rows(b.predict([o0, o1], cond, seed=0, guide=guide), n_obs_steps=2)

    for dt_ms in (-40, -20, 0, 20, 40):
        if t1 + dt_ms * 1_000_000 in states:
            print(f"state {dt_ms:+d} ms: max |diff| to the graph's second chunk", float(np.abs(chunk(states[t1 + dt_ms * 1_000_000]) - second).max()))
    base, later = states[t1], states.get(t1 + 20_000_000)
    if later is not None:
        for j in range(base.size):
            s = base.copy()
            s[j] = later[j]
            print(f"joint {j + 1} alone ({later[j] - base[j]:+.5f}): chunk moves", float(np.abs(chunk(s) - chunk(base)).max()))


if __name__ == "__main__":
    main()
