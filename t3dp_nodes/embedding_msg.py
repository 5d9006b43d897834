"""``/t3dp/instruction_embedding``: an instruction embedding on a std_msgs/Float32MultiArray.

Encoding (reliable, transient local, depth 1; language node -> policy)::

    data                  D float32 values: the projected instruction embedding c_l (D = 256 for the paper)
    layout.data_offset    0
    layout.dim[0]         label "embedding",              size D, stride D
    layout.dim[1]         label "fingerprint=<hex>",      size 1, stride 1   (TextEncoder.fingerprint())
    layout.dim[2]         label "instruction=<text>",     size 1, stride 1   (the instruction as embedded)

The metadata dimensions have size 1, so the layout still describes the D values exactly (shape D x 1 x 1) and
a generic Float32MultiArray reader sees a valid array. Metadata labels are ``key=value``; the value is
everything after the first ``=`` (an instruction may contain ``=``, ``,`` or any UTF-8 text, never a newline:
the language node flattens whitespace). The policy must compare the fingerprint with its own encoder's and
refuse an embedding from a different encoder.

The ``key=value`` helpers :func:`metadata_dims` / :func:`read_metadata` are shared with the observation
message of the perception node.

    msg = embedding_to_msg(vec, fingerprint="a1e571d33f038d04", instruction="Pick up ...")
    emb = embedding_from_msg(msg)   # InstructionEmbedding(vector=(256,) float32, fingerprint=..., instruction=...)
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
from std_msgs.msg import Float32MultiArray, MultiArrayDimension, MultiArrayLayout

from t3dp_core.deploy.embedding import EmbeddingError, InstructionEmbedding

EMBEDDING_LABEL = "embedding"


#: Malformed embeddings and messages raise the core's error (one type for both).
EmbeddingMessageError = EmbeddingError


class MetadataError(ValueError):
    """A ``key=value`` layout label is missing or malformed."""


def metadata_dims(items: Mapping[str, object]) -> list[MultiArrayDimension]:
    """One size-1 dimension per item, labelled ``key=value``."""
    dims = []
    for key, value in items.items():
        if not key or "=" in key:
            raise MetadataError(f"metadata key must be non-empty and free of '=', got {key!r}")
        dims.append(MultiArrayDimension(label=f"{key}={value}", size=1, stride=1))
    return dims


def read_metadata(layout: MultiArrayLayout) -> dict[str, str]:
    """``key -> value`` of every ``key=value`` label in ``layout.dim`` (the first dimension is skipped)."""
    out: dict[str, str] = {}
    for dim in list(layout.dim)[1:]:
        key, sep, value = dim.label.partition("=")
        if not sep:
            raise MetadataError(f"layout label {dim.label!r} is not 'key=value'")
        if int(dim.size) != 1:
            raise MetadataError(f"metadata dimension {key!r} must have size 1, got {dim.size}")
        if key in out:
            raise MetadataError(f"metadata key {key!r} appears twice")
        out[key] = value
    return out


def embedding_to_msg(vector: np.ndarray, *, fingerprint: str, instruction: str) -> Float32MultiArray:
    """Encode an embedding (validated by :class:`InstructionEmbedding`)."""
    emb = InstructionEmbedding(vector=vector, fingerprint=fingerprint, instruction=instruction)
    d = int(emb.vector.size)
    msg = Float32MultiArray()
    msg.layout.data_offset = 0
    msg.layout.dim = [MultiArrayDimension(label=EMBEDDING_LABEL, size=d, stride=d)] + metadata_dims(
        {"fingerprint": emb.fingerprint, "instruction": emb.instruction}
    )
    msg.data = emb.vector.tolist()
    return msg


def embedding_from_msg(msg: Float32MultiArray) -> InstructionEmbedding:
    """Decode; raises :class:`EmbeddingMessageError` naming the problem."""
    dims = list(msg.layout.dim)
    if not dims or dims[0].label != EMBEDDING_LABEL:
        raise EmbeddingMessageError(f"first layout dimension must be labelled {EMBEDDING_LABEL!r}")
    if int(msg.layout.data_offset) != 0:
        raise EmbeddingMessageError(f"data_offset must be 0, got {msg.layout.data_offset}")
    d = int(dims[0].size)
    data = np.asarray(msg.data, dtype=np.float32)
    if data.size != d:
        raise EmbeddingMessageError(f"layout says {d} values but data holds {data.size}")
    try:
        meta = read_metadata(msg.layout)
    except MetadataError as exc:
        raise EmbeddingMessageError(str(exc)) from None
    for key in ("fingerprint", "instruction"):
        if key not in meta:
            raise EmbeddingMessageError(f"layout has no '{key}=...' label")
    return InstructionEmbedding(vector=data, fingerprint=meta["fingerprint"], instruction=meta["instruction"])


#: Label of the message that withdraws the instruction in force (an empty embedding with the reason).
REJECTED_KEY = "rejected"


def rejection_to_msg(reason: str, *, instruction: str) -> Float32MultiArray:
    """The language side's "no valid instruction" message: zero values, ``rejected=<reason>`` and the text.

    Published on the embedding topic (latched), so a policy that starts later also holds."""
    msg = Float32MultiArray()
    msg.layout.data_offset = 0
    flat = " ".join(str(reason).split())
    msg.layout.dim = [MultiArrayDimension(label=EMBEDDING_LABEL, size=0, stride=0)] + metadata_dims(
        {REJECTED_KEY: flat, "instruction": " ".join(str(instruction).split())})
    return msg


def rejection_from_msg(msg: Float32MultiArray) -> str | None:
    """The reason of a :func:`rejection_to_msg` message, or None for any other message."""
    dims = list(msg.layout.dim)
    if not dims or dims[0].label != EMBEDDING_LABEL or int(dims[0].size) != 0:
        return None
    try:
        return read_metadata(msg.layout).get(REJECTED_KEY)
    except MetadataError:
        return None


__all__ = [
    "EmbeddingMessageError",
    "InstructionEmbedding",
    "MetadataError",
    "embedding_from_msg",
    "embedding_to_msg",
    "metadata_dims",
    "read_metadata",
    "rejection_from_msg",
    "rejection_to_msg",
]
