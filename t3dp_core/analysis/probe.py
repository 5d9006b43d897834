"""Same-state action probe (paper App. B.2): is the condition informative for control?

The robot and scene state are fixed while only the (held-out) instruction varies: for S source trajectories
(e.g. S start configurations) and K specifications, ``states[s, k]`` is the same state for every k (the
moment the expert's behaviour starts to depend on the target) and ``targets[s, k]`` is the specification's
action from there. A small MLP maps (state, condition) -> action; it is trained on some source trajectories
and evaluated on the others (leave-one-source-out folds), and the mean absolute error is reported per
condition. ``"state_only"`` has no condition and can only predict the mean action of a state.
"""

from __future__ import annotations

import numpy as np
import torch


def _fit_predict(x_tr: np.ndarray, y_tr: np.ndarray, x_te: np.ndarray, *, seed: int, steps: int, hidden: int) -> np.ndarray:
    g = torch.Generator().manual_seed(seed)
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    ym, ys = y_tr.mean(0), y_tr.std(0) + 1e-6
    xt = torch.tensor((x_tr - mu) / sd, dtype=torch.float32)
    yt = torch.tensor((y_tr - ym) / ys, dtype=torch.float32)
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(xt.shape[1], hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
                              torch.nn.Linear(hidden, yt.shape[1]))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3, weight_decay=1e-4)
    for _ in range(steps):
        idx = torch.randint(0, xt.shape[0], (min(64, xt.shape[0]),), generator=g)
        loss = torch.nn.functional.mse_loss(net(xt[idx]), yt[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = net(torch.tensor((x_te - mu) / sd, dtype=torch.float32)).numpy()
    return pred * ys + ym


def same_state_probe(states: np.ndarray, targets: np.ndarray, conditions: dict[str, np.ndarray | None], *, seed: int = 0,
                     steps: int = 1500, hidden: int = 64, spec_folds: int = 1) -> dict[str, dict[str, float]]:
    """MAE per condition; ``states``/``targets`` (S, K, ·), each condition (K, D) or None (state only).

    ``spec_folds`` = 1: folds over source trajectories only (the paper's protocol; every specification's
    condition is seen in training). ``spec_folds`` > 1: the specifications are split into that many folds too and
    each fold is evaluated on a held-out source AND specifications absent from the probe's training, so the
    condition must generalise across specifications rather than be looked up.
    """
    states, targets = np.asarray(states, float), np.asarray(targets, float)
    S, K = states.shape[:2]
    if S < 2:
        raise ValueError("the probe needs >= 2 source trajectories (train and evaluate on disjoint ones)")
    out: dict[str, dict[str, float]] = {}
    for name, cond in conditions.items():
        feats = states if cond is None else np.concatenate([states, np.broadcast_to(np.asarray(cond, float)[None], (S, K, cond.shape[1]))], axis=2)
        fold_mae = []
        spec_groups = np.array_split(np.random.default_rng(seed).permutation(K), spec_folds) if spec_folds > 1 else [np.arange(K)]
        for s in range(S):
            tr = [i for i in range(S) if i != s]
            for group in spec_groups:
                train_specs = np.setdiff1d(np.arange(K), group) if spec_folds > 1 else np.arange(K)
                x_tr = feats[tr][:, train_specs].reshape(-1, feats.shape[2])
                y_tr = targets[tr][:, train_specs].reshape(-1, targets.shape[2])
                pred = _fit_predict(x_tr, y_tr, feats[s][group], seed=seed + s, steps=steps, hidden=hidden)
                fold_mae.append(float(np.abs(pred - targets[s][group]).mean()))
        out[name] = {"mae": float(np.mean(fold_mae)), "mae_std": float(np.std(fold_mae)), "folds": len(fold_mae)}
    return out
