"""Camera-to-robot calibration files: the one format perception, ``bag to-dataset`` and the twin all read."""

from t3dp_core.calibration.file import (
    Calibration,
    CalibrationError,
    Provenance,
    Workspace,
    load_calibration,
    save_calibration,
)

__all__ = ["Calibration", "CalibrationError", "Provenance", "Workspace", "load_calibration", "save_calibration"]
