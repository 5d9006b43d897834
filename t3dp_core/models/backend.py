"""Names of the ways the denoiser can run (torch-free, for parameter checks); see :mod:`t3dp_core.models.inference`."""

from typing import Literal

__all__ = ["BACKENDS", "Backend"]

Backend = Literal["traced", "eager"]
#: ``traced``: the U-Net step as a TorchScript trace (the default); ``eager``: the modules as written.
BACKENDS: tuple[Backend, ...] = ("traced", "eager")
