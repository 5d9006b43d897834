"""Where the files that ship in this repository live: one definition for every module that reads them.

t3dp runs from a checkout (``pip install -e .``, what ``make`` sets up): the shipped bundle, the twin's
calibration and the Fast DDS profile are files of the checkout, not package data. :func:`shipped` names the
file and how to get it when a non-editable install has no checkout around it.
"""

from __future__ import annotations

from pathlib import Path

#: The checkout's root (the folder holding ``pyproject.toml``).
REPO_ROOT = Path(__file__).resolve().parents[1]
#: The bundle ``t3dp demo`` runs (``bundles/``).
SHIPPED_BUNDLE = REPO_ROOT / "bundles" / "move_pill_bottle_fine"
#: Calibration files (``calibration/``); the twin's D435i is ``twin_d435i.yaml``.
CALIBRATION_DIR = REPO_ROOT / "calibration"
TWIN_CALIBRATION_FILE = CALIBRATION_DIR / "twin_d435i.yaml"
#: The Fast DDS shared-memory profile for 640x480 clouds (``config/``).
FASTDDS_PROFILE = REPO_ROOT / "config" / "fastdds_shm.xml"
#: Every node's parameters (the ament package holds the file; ``config/params.yaml`` links to it).
PARAMS_FILE = REPO_ROOT / "config" / "params.yaml"


class ShippedFileMissing(FileNotFoundError):
    """A file that ships with the t3dp checkout is not there (a non-editable install, or a damaged checkout)."""


def shipped(path: Path) -> Path:
    """``path`` if it exists, else :class:`ShippedFileMissing` naming it and the fix."""
    if not path.exists():
        raise ShippedFileMissing(f"{path} is missing: t3dp reads it from its checkout; install with "
                                 "`pip install -e <checkout>` (what `make` does) or restore the file")
    return path


__all__ = ["CALIBRATION_DIR", "FASTDDS_PROFILE", "PARAMS_FILE", "REPO_ROOT", "SHIPPED_BUNDLE", "ShippedFileMissing",
           "TWIN_CALIBRATION_FILE", "shipped"]
