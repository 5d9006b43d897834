"""Does a language representation preserve the geometry of the specifications? (paper Table 6)

- Spearman correlation between the pairwise specification distances (Euclidean, [m]) and the pairwise
  embedding distances (cosine distance), over all pairs of held-out specifications;
- kNN@3: for each specification, the fraction of its 3 nearest specifications that are also among the 3
  nearest in embedding space, averaged.

    report = specification_geometry(specs (K, d), embeddings (K, D))
"""

from __future__ import annotations

import numpy as np
from scipy.stats import spearmanr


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


def specification_geometry(specs: np.ndarray, embeddings: np.ndarray, *, k: int = 3) -> dict[str, float]:
    specs, embeddings = np.asarray(specs, float), np.asarray(embeddings, float)
    if specs.shape[0] != embeddings.shape[0]:
        raise ValueError(f"{specs.shape[0]} specifications but {embeddings.shape[0]} embeddings")
    iu = np.triu_indices(specs.shape[0], 1)
    rho = spearmanr(_pairwise(specs, "euclidean")[iu], _pairwise(embeddings, "cosine")[iu]).statistic
    return {"spearman": float(rho), f"knn@{k}": knn_preservation(specs, embeddings, k=k), "specifications": int(specs.shape[0])}
