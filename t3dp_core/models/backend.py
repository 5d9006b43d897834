"""Names of the ways the denoiser can run (torch-free, for parameter checks); see :mod:`t3dp_core.models.inference`."""

from typing import Literal

__all__ = ["BACKENDS", "DEFAULT_BACKEND", "Backend"]

Backend = Literal["onnx", "traced", "eager"]
#: ``onnx``: the U-Net step exported to ONNX and run by ONNX Runtime (the default; ``onnxruntime`` and ``onnx``
#: are dependencies of the project); ``traced``: the step as a TorchScript trace (bit-identical to eager at the
#: ``cpu`` widths); ``eager``: the modules as written.
BACKENDS: tuple[Backend, ...] = ("onnx", "traced", "eager")
#: What bundles, the policy node and the twin evaluation run unless told otherwise.
DEFAULT_BACKEND: Backend = BACKENDS[0]
