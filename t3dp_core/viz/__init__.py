"""Rerun recording of what the stack sees and decides (used by the viz node, the twin evaluator and the demo)."""

from t3dp_core.viz.recorder import RerunRecorder, default_blueprint

__all__ = ["RerunRecorder", "default_blueprint"]
