"""The Rerun recorder writes a readable .rrd with the stack's entities."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from t3dp_core.calibration.defaults import twin_calibration
from t3dp_core.kinematics.piper import READY_Q
from t3dp_core.pointcloud import xyz_view
from t3dp_core.pointcloud.synthetic import scene_cloud
from t3dp_core.viz import RerunRecorder


def test_recording_holds_every_entity(tmp_path):
    calib = twin_calibration()
    path = tmp_path / "run.rrd"
    chunk = np.repeat(np.asarray(READY_Q, float)[None], 16, axis=0)
    with RerunRecorder("t3dp_test", rrd_path=path) as rec:
        rec.workspace(calib.workspace.min, calib.workspace.max)
        rec.raw_cloud(np.asarray(xyz_view(scene_cloud(calib))), calib.T_base_camera, stamp_ns=1)
        rec.policy_points(np.zeros((512, 3), np.float32), stamp_ns=1)
        rec.chunk(chunk, stamp_ns=1, period_s=0.1)
        rec.instruction("Pick up the pill bottle and place it at x 30 cm, y 5 cm.", stamp_ns=1)
        rec.latency("policy_ms", 21.0, stamp_ns=1)
    assert path.stat().st_size > 10_000
    printed = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "print", str(path)], capture_output=True, text=True, timeout=60)
    assert printed.returncode == 0, printed.stderr[-500:]
    for entity in ("/world/camera/raw_points", "/world/policy_points", "/world/chunk/ee_path", "/chunk/joint1", "/chunk/gripper",
                   "/commands/joint3", "/latency/policy_ms", "/instruction", "/world/workspace"):
        assert f" - {entity} - " in printed.stdout, entity


def test_recorder_needs_a_sink():
    with pytest.raises(ValueError, match="rrd_path"):
        RerunRecorder("t3dp_test")
