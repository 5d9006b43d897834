"""Does a language representation preserve the geometry of the specifications? (paper Table 6)

- Spearman correlation between the pairwise specification distances (Euclidean, [m]) and the pairwise
  embedding distances (cosine distance), over all pairs of held-out specifications;
- kNN@3: for each specification, the fraction of its 3 nearest specifications that are also among the 3
  nearest in embedding space, averaged.

- read-out error: a ridge regression from condition to specification, fitted on the TRAINING instructions
  (regularisation chosen by leave-one-out on them, ``sklearn.linear_model.RidgeCV``) and scored on the held-out
  ones: the mean Euclidean error [cm] of the specification read back. It asks what placement needs - does the
  condition vary smoothly enough with the target to interpolate between training targets? - where Spearman and
  kNN only ask whether distances are ordered alike.

    report = specification_geometry(specs (K, d), embeddings (K, D), train_specs=(N, d), train_embeddings=(N, D))
    report = condition_geometry(embed, task="move_pill_bottle", split="dev")   # embed: instruction -> condition

``t3dp bundle geometry BUNDLE_OR_TEXT_DIR --split dev`` prints the same for a bundle's (or a stage II checkpoint's)
text side, so a representation can be judged minutes after stage II, before stage III is trained.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.stats import spearmanr

from t3dp_core.tasks import TRAINED_PHRASING


def _pairwise(x: np.ndarray, metric: str) -> np.ndarray:
    if metric == "cosine":
        u = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
        return 1.0 - u @ u.T
    return np.linalg.norm(x[:, None] - x[None], axis=-1)


def knn_preservation(specs: np.ndarray, embeddings: np.ndarray, *, k: int = 3) -> float:
    ds, de = _pairwise(np.asarray(specs, float), "euclidean"), _pairwise(np.asarray(embeddings, float), "cosine")
    n = ds.shape[0]
    if n <= k:
        raise ValueError(f"kNN@{k} needs more than {k} specifications, got {n}")
    np.fill_diagonal(ds, np.inf)
    np.fill_diagonal(de, np.inf)
    hits = [len(set(np.argsort(ds[i], kind="stable")[:k]) & set(np.argsort(de[i], kind="stable")[:k])) / k for i in range(n)]
    return float(np.mean(hits))


def specification_readout_cm(train_specs: np.ndarray, train_embeddings: np.ndarray, specs: np.ndarray, embeddings: np.ndarray) -> float:
    """Mean error [cm] of the specification [m] read back from held-out conditions by a ridge fit on training ones."""
    from t3dp_core.models.readout import fit_ridge

    train_specs, train_embeddings = np.asarray(train_specs, float), np.asarray(train_embeddings, float)
    if train_specs.shape[0] != train_embeddings.shape[0] or train_specs.shape[0] < 3:
        raise ValueError(f"the read-out needs >= 3 training pairs, got {train_specs.shape[0]} specifications and "
                         f"{train_embeddings.shape[0]} embeddings")
    weight, bias, _ = fit_ridge(train_embeddings, train_specs)
    predicted = np.asarray(embeddings, float) @ weight.T + bias
    return float(np.linalg.norm(predicted - np.asarray(specs, float), axis=1).mean() * 100.0)


def specification_geometry(specs: np.ndarray, embeddings: np.ndarray, *, k: int = 3, train_specs: np.ndarray | None = None,
                           train_embeddings: np.ndarray | None = None) -> dict[str, float]:
    specs, embeddings = np.asarray(specs, float), np.asarray(embeddings, float)
    if specs.shape[0] != embeddings.shape[0]:
        raise ValueError(f"{specs.shape[0]} specifications but {embeddings.shape[0]} embeddings")
    iu = np.triu_indices(specs.shape[0], 1)
    rho = spearmanr(_pairwise(specs, "euclidean")[iu], _pairwise(embeddings, "cosine")[iu]).statistic
    out = {"spearman": float(rho), f"knn@{k}": knn_preservation(specs, embeddings, k=k), "specifications": int(specs.shape[0])}
    if train_specs is not None and train_embeddings is not None:
        out["readout_cm"] = specification_readout_cm(train_specs, train_embeddings, specs, embeddings)
    return out


def condition_geometry(embed: Callable[[str], np.ndarray], *, task: str, split: str, k: int = 3,
                       phrasing: str = TRAINED_PHRASING) -> dict[str, float]:
    """:func:`specification_geometry` of the conditions ``embed`` gives the task's instructions of ``split`` in
    ``phrasing`` (:attr:`t3dp_core.tasks.TaskSpec.phrasing_names`), the read-out fitted on the training split's
    instructions in the trained phrasing (the template): how far a text side's trained reading carries to a wording
    no demonstration used. ``embed``: instruction -> condition vector, e.g.
    :meth:`t3dp_core.models.condition.TextConditioner.embed`."""
    from t3dp_core.tasks import get_task

    spec = get_task(task)
    splits = spec.splits()
    if split not in splits:
        raise ValueError(f"unknown split {split!r}; choose from {', '.join(splits)}")

    spec.phrasing_template(phrasing)  # an unknown phrasing fails before anything is embedded

    def conditions(specs: np.ndarray, wording: str) -> np.ndarray:
        return np.stack([np.asarray(embed(spec.format_instruction(s, phrasing=wording)), float).reshape(-1) for s in specs])

    train = splits["train"]
    return specification_geometry(splits[split], conditions(splits[split], phrasing), k=k, train_specs=train,
                                  train_embeddings=conditions(train, TRAINED_PHRASING))
