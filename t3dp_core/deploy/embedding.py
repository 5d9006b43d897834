"""An instruction embedding as the policy receives it: the condition vector, the fingerprint of the text side
that computed it, and the instruction. The ROS encoding is in :mod:`t3dp_nodes.codecs`."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

_HEX = re.compile(r"^[0-9a-f]+$")


class EmbeddingError(ValueError):
    """An instruction embedding is malformed (shape, NaN/inf, fingerprint, multi-line instruction)."""


@dataclass(frozen=True)
class InstructionEmbedding:
    """One embedded instruction: ``vector`` (D,) float32, the encoder ``fingerprint`` (hex) and the text."""

    vector: np.ndarray
    fingerprint: str
    instruction: str

    def __post_init__(self) -> None:
        vec = np.asarray(self.vector, dtype=np.float32)
        if vec.ndim != 1 or vec.size == 0:
            raise EmbeddingError(f"embedding must be a non-empty 1-D vector, got shape {vec.shape}")
        if not np.all(np.isfinite(vec)):
            raise EmbeddingError("embedding holds NaN/inf values")
        if not _HEX.match(self.fingerprint or ""):
            raise EmbeddingError(f"fingerprint must be lowercase hex digits, got {self.fingerprint!r}")
        if "\n" in self.instruction or "\r" in self.instruction:
            raise EmbeddingError("instruction must be one line")
        object.__setattr__(self, "vector", vec)


__all__ = ["EmbeddingError", "InstructionEmbedding"]
