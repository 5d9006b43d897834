"""The ament package as a robot builds it: ``colcon build`` of a copy of ``ros2_ws/src/t3dp_ros`` alone (pip
colcon-core + colcon-ros + ros-jazzy-ament-package, the [dev] extra), then every installed executable starts from
the install space, with only ``install/setup.sh`` sourced, and stops cleanly on Ctrl-C."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from test_graph import PKG, _console_scripts

pytestmark = pytest.mark.slow

#: Parameters that let each executable come up without a robot, a bundle or a display: lifecycle nodes stay
#: unconfigured (their resources are made in on_configure), the viz node needs an output.
START_ARGS = {
    "perception": ["-p", "autostart:=false"],
    "language": ["-p", "autostart:=false"],
    "policy": ["-p", "autostart:=false"],
    "bridge": ["-p", "autostart:=false"],
    "twin": [],
    "viz": ["-p", "rrd:={tmp}/viz.rrd"],
}


@pytest.fixture(scope="module")
def install(tmp_path_factory) -> Path:
    ws = tmp_path_factory.mktemp("ws")
    shutil.copytree(PKG, ws / "src" / "t3dp_ros")  # a copy of the package alone, links resolved
    colcon = Path(sys.executable).with_name("colcon")
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    res = subprocess.run([str(colcon), "build", "--event-handlers", "console_direct-"], cwd=ws, env=env,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return ws / "install"


def test_colcon_installs_every_console_script_with_an_env_shebang(install):
    lib = install / "t3dp_ros" / "lib" / "t3dp_ros"
    assert sorted(p.name for p in lib.iterdir()) == sorted(_console_scripts())
    for exe in lib.iterdir():
        # not the interpreter colcon ran under: the apt ROS's python3 on a robot, the activated venv's here
        assert exe.read_text().splitlines()[0] == "#!/usr/bin/env python3", exe
    share = install / "t3dp_ros" / "share" / "t3dp_ros"
    assert (share / "config" / "params.yaml").is_file() and (share / "launch" / "t3dp.launch.py").is_file()
    assert (install / "t3dp_ros" / "share" / "ament_index" / "resource_index" / "packages" / "t3dp_ros").is_file()


def _start(install: Path, name: str, tmp: Path) -> subprocess.Popen:
    args = " ".join(a.format(tmp=tmp) for a in START_ARGS[name])
    exe = install / "t3dp_ros" / "lib" / "t3dp_ros" / name
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "COLCON_CURRENT_PREFIX": str(install)}
    env.pop("PYTHONPATH", None)  # only what setup.sh adds
    return subprocess.Popen(["sh", "-c", f'. "{install}/setup.sh" && exec "{exe}" --ros-args -r __node:=ci_{name} {args}'],
                            cwd=tmp, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_every_installed_executable_starts_and_stops_on_ctrl_c(install, tmp_path, ctx):
    from rclpy.node import Node

    probe = Node("colcon_probe", context=ctx)
    procs = {name: _start(install, name, tmp_path) for name in START_ARGS}
    try:
        deadline = time.monotonic() + 120
        missing = set(procs)
        while missing and time.monotonic() < deadline:
            for name, proc in procs.items():
                assert proc.poll() is None, f"{name} exited {proc.returncode}: {proc.stdout.read()[-2000:]}"
            missing -= {n.removeprefix("ci_") for n in probe.get_node_names()}
            time.sleep(0.2)
        assert not missing, f"not in the ROS graph after 120 s: {sorted(missing)}"
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        codes = {}
        for name, proc in procs.items():
            try:
                codes[name] = proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                codes[name] = "killed"
        probe.destroy_node()
    assert codes == dict.fromkeys(procs, 0), {n: (c, procs[n].stdout.read()[-1500:]) for n, c in codes.items() if c != 0}
