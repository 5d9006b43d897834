"""ONNX Runtime on the CPU, as the text encoder's and the denoiser's exports run: one definition of whether it is
installed, of the session settings, and of when an export no longer holds the module's weights.

Used by :class:`t3dp_core.models.text_encoder.TextEncoder` (``inference: onnx``) and
:class:`t3dp_core.models.inference.OnnxDenoiser`; imports ``onnxruntime`` only when a session is made.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

__all__ = ["available", "cpu_session", "weights_version"]


def available() -> bool:
    """ONNX Runtime and the ``onnx`` exporter package are installed (dependencies of the project)."""
    return importlib.util.find_spec("onnxruntime") is not None and importlib.util.find_spec("onnx") is not None


def cpu_session(graph: bytes) -> Any:
    """An ``onnxruntime.InferenceSession`` of a serialised graph on the CPU execution provider, all graph
    optimisations on, torch's intra-op thread count (the caller's ``torch.set_num_threads``), one inter-op thread,
    errors only in the log."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = torch.get_num_threads()
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3  # errors only
    return ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])


def weights_version(params: Sequence[Tensor]) -> tuple[int, ...]:
    """Changes whenever one of ``params`` is written in place (a checkpoint loaded, LoRA merged): an exported
    graph holds a copy of the weights, so a new version means a new export. (Over a list kept from the export:
    walking a module tree for its parameters costs milliseconds a call.)"""
    return tuple(p._version for p in params)
