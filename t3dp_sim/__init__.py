"""MuJoCo digital twin of the PiPer + D435i cell.

Off-screen rendering needs ``MUJOCO_GL``; it defaults to ``egl`` here (set ``MUJOCO_GL=osmesa`` to override)
before MuJoCo is first imported.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
