"""Rerun recording of what the stack sees and decides (used by the viz node, ``t3dp viz``, the twin evaluator and
the demo). :mod:`t3dp_core.viz.bag` logs a recorded bag; :mod:`t3dp_core.viz.messages` reads the graph's messages.

The recorder's names are imported on first use (``import rerun`` takes ~1 s): the viz node's module, which
``t3dp up`` and the params checks import, stays light.
"""

from __future__ import annotations

from typing import Any

__all__ = ["RecordingError", "RerunRecorder", "default_blueprint"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from t3dp_core.viz import recorder

        return getattr(recorder, name)
    raise AttributeError(f"module 't3dp_core.viz' has no attribute {name!r}")
