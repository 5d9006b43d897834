"""Max-pooled per-point MLPs (PointNet, DP3's encoder) with a backward pass over the winning points only.

    pooled = max_pool_mlp(mlp, points)      # (B, N, 3) -> (B, C): max over the N points of mlp(points)

Through a max-pool only the point that wins a channel receives that channel's gradient, and the per-point MLP
computes each point on its own (Linear, LayerNorm over the point's own features, ReLU): every other point's
activations take no part in the backward pass. So while the MLP trains, :func:`max_pool_mlp` runs it once
without autograd over every point to find each cloud's winners (at most C of N; 35-50 of 512 on move_pill_bottle),
then again with autograd over those only, and pools that. The result is the same value, and the same gradient
(float summation order aside), at about half the cost of stage III's point encoder on this CPU
(``t3dp bench train``: the baseline path pools densely). Without autograd (inference, a frozen encoder) it is
the plain dense max.

Written here rather than taken from a library: the trick is the exactness argument above and four tensor ops,
and we know of no maintained point-cloud library for a CPU-only install that provides it.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["max_pool_mlp", "winner_points"]


def winner_points(points: Tensor, features: Tensor) -> Tensor:
    """The points that win at least one channel of ``features`` (B, N, C) in their cloud, in their original order:
    (B, K, 3), K the largest number of winners of any cloud; a cloud with fewer is filled with its other points
    in order (they win nothing, so the max over the K is the max over all N)."""
    b, n = features.shape[:2]
    wins = torch.zeros(b, n, dtype=torch.bool, device=features.device)
    wins.scatter_(1, features.max(dim=1).indices, True)  # max's indices: faster than argmax here
    k = int(wins.sum(dim=1).max())
    order = torch.argsort(wins.to(torch.int8), dim=1, descending=True, stable=True)[:, :k]
    return torch.gather(points, 1, order.unsqueeze(-1).expand(-1, -1, points.shape[-1]))


def max_pool_mlp(mlp: nn.Module, points: Tensor, *, sparse_backward: bool = True) -> Tensor:
    """``mlp(points).max(dim=1).values`` for (B, N, D) points: (B, C). ``mlp`` must act on each point alone (no
    batch statistics, no attention between points). With autograd on and ``mlp`` trainable (and
    ``sparse_backward``), the autograd pass runs over each cloud's winning points only (see the module doc)."""
    if sparse_backward and points.shape[1] > 1 and torch.is_grad_enabled() and any(p.requires_grad for p in mlp.parameters()):
        with torch.no_grad():
            points = winner_points(points, mlp(points))
    return mlp(points).max(dim=1).values
