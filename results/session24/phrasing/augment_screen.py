"""python augment_screen.py TASK BUNDLE: would fitting `readout`'s ridge on several wordings carry it to another?
A screen on the dev split (never held out): the ridge (leave-one-out penalty, as stage II fits it) from BUNDLE's
frozen pooled text features to the training specifications [m], fitted on the training instructions in one, two
or three phrasings, scored on the dev instructions in every phrasing (mean read-out error [cm]). The
specification stands in for the demonstrated outcome (they differ by the expert's placement error, < 1 cm)."""
import sys

import numpy as np

from t3dp_core.models.condition import TextConditioner
from t3dp_core.models.readout import fit_ridge
from t3dp_core.tasks import get_task

task, path = sys.argv[1], sys.argv[2]
cond, spec = TextConditioner.load(path), get_task(task)
splits = spec.splits()


def features(specs: np.ndarray, phrasing: str) -> np.ndarray:
    texts = [spec.format_instruction(s, phrasing=phrasing) for s in specs]
    return np.stack([cond.encoder.embed([t], projected=False)[0].detach().numpy() for t in texts])


F = {(split, p): features(splits[split], p) for split in ("train", "dev") for p in spec.phrasing_names}
for fit_on in (spec.phrasing_names[:1], spec.phrasing_names[:2], spec.phrasing_names[:3]):
    W, b, _ = fit_ridge(np.concatenate([F[("train", p)] for p in fit_on]), np.concatenate([splits["train"]] * len(fit_on)))
    errors = {p: float(np.linalg.norm(F[("dev", p)] @ W.T + b - splits["dev"], axis=1).mean() * 100) for p in spec.phrasing_names}
    print(f"{task} fitted on {' + '.join(fit_on):<28} dev read-out [cm]: " + ", ".join(f"{p} {e:.2f}" for p, e in errors.items()))
