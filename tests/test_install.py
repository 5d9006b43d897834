"""A non-editable install (a wheel, ``pip install .``) ships what t3dp reads at run time and finds it inside itself.

The wheel is built from a copy of the checkout's files (what git tracks or would add, symbolic links kept as
links), so the build writes nothing into the checkout and uses nothing git does not hold. It is installed without
its dependencies into a fresh venv that reuses this venv's installed packages through a ``.pth`` line (a ``.pth``
in a folder named that way is not run, so the editable t3dp of this venv stays out), and everything runs from a
working directory outside the checkout. The ROS wheels' ``ros_wheels_bootstrapper.pth`` of this venv (it sets
LD_LIBRARY_PATH and re-executes Python) does not run in that venv, but this process already ran it, and its
environment passes to the installed ``t3dp demo``, which then runs the ROS graph as a user's install does.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from t3dp_core import paths

REPO = Path(__file__).resolve().parents[1]
DATA = "t3dp_core/_data"


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _expected() -> dict[str, str]:
    """Every shipped file, by its path inside the wheel, with the sha256 of the checkout's file."""
    out = {}
    for name, path in paths.SHIPPED_PATHS.items():
        files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
        assert files, f"{name}: nothing to ship"
        for f in files:
            out[f"{DATA}/{name}/{f.relative_to(path)}" if path.is_dir() else f"{DATA}/{name}"] = _sha(f.read_bytes())
    return out


def _copy_checkout(dst: Path) -> None:
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                                capture_output=True, check=True).stdout.decode().split("\0")
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"not a git checkout: {exc}")
    for rel in filter(None, listed):
        src, out = REPO / rel, dst / rel
        if not os.path.lexists(src):  # deleted in the work tree
            continue
        out.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            out.symlink_to(os.readlink(src))
        elif src.is_file():
            shutil.copy2(src, out)


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "FASTRTPS_DEFAULT_PROFILES_FILE")}
    return {**env, "PYTHONNOUSERSITE": "1"}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("src")
    _copy_checkout(src)
    assert (src / DATA / "bundles").is_symlink(), "t3dp_core/_data/bundles should link to the checkout's bundles/"
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index",
                    "-w", str(out), str(src)], check=True, env=_env(), timeout=300)
    (whl,) = out.glob("t3dp-*.whl")
    return whl


@pytest.mark.slow
def test_the_wheel_ships_every_file_t3dp_reads(wheel):
    """Each file of the shipped bundle, the twin's calibration, the Fast DDS profile and params.yaml (the ament
    package's file behind the links) is in the wheel, byte for byte; nothing else is package data."""
    expected = _expected()
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        missing = sorted(set(expected) - names)
        assert not missing, f"not in {wheel.name}: {missing}"
        for name, sha in expected.items():
            assert _sha(z.read(name)) == sha, name
        assert _sha(z.read(f"{DATA}/config/params.yaml")) == _sha((REPO / "ros2_ws/src/t3dp_ros/config/params.yaml").read_bytes())
    assert sorted(n for n in names if n.startswith(DATA + "/")) == sorted(expected)
    assert not [n for n in names if not n.startswith(DATA + "/") and not n.endswith(".py") and ".dist-info/" not in n]


@pytest.mark.slow
def test_an_installed_wheel_finds_its_files_in_itself(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps", "--no-index",
                    "--ignore-installed", str(wheel)], check=True, env=_env(), timeout=300)
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    deps = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    (site / "t3dp_deps.pth").write_text("".join(f"{d}\n" for d in deps))  # after the install: pip sees no other t3dp
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    code = ("import json, t3dp_core, t3dp_core.paths as p; from t3dp_nodes.transport import use_shm_profile; "
            "print(json.dumps({'package': t3dp_core.__file__, 'repo_root': p.REPO_ROOT and str(p.REPO_ROOT), "
            "'dds': use_shm_profile(), 'shipped': {k: str(v) for k, v in p.SHIPPED_PATHS.items()}}))")
    out = subprocess.run([str(py), "-c", code], cwd=run_dir, capture_output=True, text=True, env=_env(), timeout=300)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.splitlines()[-1])
    package = Path(got["package"]).parent
    assert package == site / "t3dp_core", got  # the installed copy, not the checkout's editable one
    assert got["repo_root"] is None and Path(got["dds"]) == package / "_data/config/fastdds_shm.xml"
    assert set(got["shipped"]) == set(paths.SHIPPED_PATHS)
    for name, where in got["shipped"].items():
        where = Path(where)
        assert where == package / "_data" / name and where.exists() and not where.is_symlink(), (name, where)
        assert REPO not in where.resolve().parents, (name, where)
    installed_bundle = Path(got["shipped"]["bundles/move_pill_bottle_slots"])
    for f in paths.SHIPPED_BUNDLE.iterdir():
        assert _sha((installed_bundle / f.name).read_bytes()) == _sha(f.read_bytes()), f.name
    # end to end, cheaply: the installed command loads the installed bundle (the demo's default) from outside the checkout
    info = subprocess.run([str(venv / "bin" / "t3dp"), "bundle", "info", str(installed_bundle)], cwd=run_dir,
                          capture_output=True, text=True, env=_env(), timeout=300)
    assert info.returncode == 0, info.stderr
    assert f"path: {installed_bundle}" in info.stdout and "task: move_pill_bottle" in info.stdout, info.stdout
    # and `t3dp demo` itself, ROS included: the ROS wheels' bootstrap ran for this process (its LD_LIBRARY_PATH and
    # guard variable reach the installed command through _env), so the installed command runs the whole graph, a
    # process per node, with the installed bundle, params files, calibration and text encoder
    demo = run_dir / "demo"
    ran = subprocess.run([str(venv / "bin" / "t3dp"), "demo", "--episodes", "1", "--out", str(demo)], cwd=run_dir,
                         capture_output=True, text=True, env=_env(), timeout=600)
    assert ran.returncode == 0, ran.stdout[-2000:] + ran.stderr[-3000:]
    assert f"configured: bundle {installed_bundle} " in ran.stderr, ran.stderr[-3000:]  # the policy node loaded it
    (result,) = json.loads((demo / "demo.json").read_text())
    assert result["error"] is None and result["mode"] == "processes" and result["commands"] > 0, result
    (episode,) = result["episodes"]
    # the episode ran to its end through the graph; whether it places the bottle is the policy's business, and
    # tests/test_graph.py and the results check that, not an install test
    assert episode["complete"] and episode["commands"] > 0, episode
    assert (demo / "demo.rrd").is_file() and (demo / "bag_1").is_dir()
