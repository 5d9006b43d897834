"""Where the files that ship with t3dp live: one definition for every module that reads them.

They are package data of ``t3dp_core``, found with :mod:`importlib.resources` under ``t3dp_core/_data/``, so an
editable checkout (``pip install -e .``, what ``make`` sets up), ``pip install .`` and a wheel find them alike:

* in the checkout, ``t3dp_core/_data/{bundles,calibration,config}`` are symbolic links to the checkout's
  ``bundles/``, ``calibration/`` and ``config/`` (the files live there, where the docs and ``ros2_ws`` name them;
  ``config/params.yaml`` is itself a link to the ament package's ``ros2_ws/src/t3dp_ros/config/params.yaml``);
* a wheel holds copies of exactly the files :data:`SHIPPED_PATHS` names (``[tool.setuptools.package-data]`` of
  ``pyproject.toml``; the build follows the links).

The paths below are absolute, with the links of ``_data`` resolved (in the checkout ``SHIPPED_BUNDLE`` is
``<checkout>/bundles/move_pill_bottle_slots``, as before; installed it is inside ``site-packages/t3dp_core/_data``).
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

#: The package-data folder (``t3dp_core/_data``; in the checkout its entries link to the checkout's folders).
DATA_DIR = Path(str(files("t3dp_core").joinpath("_data")))


def _data_path(name: str) -> Path:
    """``name`` (``folder/...``) under :data:`DATA_DIR`, its top folder's link resolved (the file itself is not)."""
    top, _, rest = name.partition("/")
    return (DATA_DIR / top).resolve() / rest


def _checkout_root() -> Path | None:
    link = DATA_DIR / "config"
    if link.is_symlink():
        root = link.resolve().parent
        if (root / "pyproject.toml").is_file():
            return root
    return None


#: The checkout's root (the folder holding ``pyproject.toml``) when t3dp runs from one (editable install);
#: None when installed from a wheel or ``pip install .``. Nothing t3dp runs may need it.
REPO_ROOT: Path | None = _checkout_root()
#: The bundle ``t3dp demo`` runs (``bundles/``).
SHIPPED_BUNDLE = _data_path("bundles/move_pill_bottle_slots")
#: Calibration files (``calibration/``); the twin's D435i is ``twin_d435i.yaml`` (the only one that ships).
CALIBRATION_DIR = _data_path("calibration/")
TWIN_CALIBRATION_FILE = CALIBRATION_DIR / "twin_d435i.yaml"
#: The Fast DDS shared-memory profile for 640x480 clouds (``config/``).
FASTDDS_PROFILE = _data_path("config/fastdds_shm.xml")
#: Every node's parameters (the ament package holds the file; ``config/params.yaml`` links to it).
PARAMS_FILE = _data_path("config/params.yaml")
#: What ``t3dp demo`` changes in :data:`PARAMS_FILE`, layered over it (``config/``).
DEMO_PARAMS_OVERLAY = _data_path("config/demo.yaml")

#: Everything that ships, by its name under ``t3dp_core/_data/`` (= its path in the checkout). A folder ships
#: with every file in it. ``[tool.setuptools.package-data]`` lists the same names (tests/test_install.py).
SHIPPED_PATHS: dict[str, Path] = {
    "bundles/move_pill_bottle_slots": SHIPPED_BUNDLE,
    "calibration/twin_d435i.yaml": TWIN_CALIBRATION_FILE,
    "config/fastdds_shm.xml": FASTDDS_PROFILE,
    "config/params.yaml": PARAMS_FILE,
    "config/demo.yaml": DEMO_PARAMS_OVERLAY,
}


class ShippedFileMissing(FileNotFoundError):
    """A file that ships with t3dp is not there (a damaged install or checkout)."""


def shipped(path: Path) -> Path:
    """``path`` if it exists, else :class:`ShippedFileMissing` naming it and the fix."""
    if not path.exists():
        raise ShippedFileMissing(f"{path} is missing: it ships with t3dp (package data in t3dp_core/_data); "
                                 "reinstall t3dp (`pip install <checkout or wheel>`, or `pip install -e <checkout>`) "
                                 "or restore the file")
    return path


__all__ = ["CALIBRATION_DIR", "DATA_DIR", "DEMO_PARAMS_OVERLAY", "FASTDDS_PROFILE", "PARAMS_FILE", "REPO_ROOT", "SHIPPED_BUNDLE", "SHIPPED_PATHS",
           "ShippedFileMissing", "TWIN_CALIBRATION_FILE", "shipped"]
