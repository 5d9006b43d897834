"""python slots_screen.py > slots_screen.txt: what should `slots`' ridge read? A screen on the dev split (never held
out), fitted on the template's training instructions only (to the specifications [m], the stand-in for the
demonstrated outcome), scored on the dev instructions in every phrasing (mean read-out error [cm]). Frozen MiniLM
reading numerals by value (`raw_num`'s encoder, the one `readout` and `slots` build). Features:

- pooled: the mean contextual token (`readout`);
- numeral tokens: [sum v_i h_i, sum h_i] over each numeral's contextual placeholder state h_i (unit norm);
- word before, contextual: the same over the contextual state of the token just before each numeral;
- word before, word table: the same over that token's input embedding (`slots`: no transformer runs).
"""
import numpy as np
import torch

from t3dp_core.models.condition import build_conditioner
from t3dp_core.models.readout import fit_ridge, numeral_word_features
from t3dp_core.models.text_encoder import _last_hidden_module
from t3dp_core.tasks import get_task

cond = build_conditioner("raw_num")
enc = cond.encoder


@torch.no_grad()
def contextual(text: str) -> dict[str, np.ndarray]:
    b = enc.tokenize([text])
    words = enc.hf_model.get_input_embeddings()(b["input_ids"])
    inputs = words + (b["number_values"] / enc.config.number_scale).unsqueeze(-1) * enc.number_embed
    h = _last_hidden_module(enc.hf_model, inputs)(inputs, b["attention_mask"])[0].double()
    h = h / h.norm(dim=-1, keepdim=True)
    where = (b["input_ids"][0] == enc.number_token_id).nonzero().flatten()
    values = b["number_values"][0, where].double().numpy()
    return {"numeral tokens": numeral_word_features(h[where].numpy(), values, scale=enc.config.number_scale),
            "word before, contextual": numeral_word_features(h[where - 1].numpy(), values, scale=enc.config.number_scale)}


def features(text: str) -> dict[str, np.ndarray]:
    ids, words, values, _ = enc.numeral_words(text)
    return {"pooled (readout)": enc.embed([text], projected=False)[0].numpy(), **contextual(text),
            "word before, word table (slots)": numeral_word_features(words, values, scale=enc.config.number_scale)}


for name in ("move_pill_bottle", "move_stapler", "reach"):
    task = get_task(name)
    splits = task.splits()
    F = {(split, p): [features(task.format_instruction(s, phrasing=p)) for s in splits[split]]
         for split in ("train", "dev") for p in task.phrasing_names}
    for kind in F[("train", "template")][0]:
        W, b, _ = fit_ridge(np.stack([f[kind] for f in F[("train", "template")]]), splits["train"])
        errors = {p: np.linalg.norm(np.stack([f[kind] for f in F[("dev", p)]]) @ W.T + b - splits["dev"], axis=1).mean() * 100
                  for p in task.phrasing_names}
        print(f"{name:<16} {kind:<32} dev read-out [cm]: " + ", ".join(f"{p} {e:.2f}" for p, e in errors.items()), flush=True)
