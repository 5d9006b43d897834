"""One Rerun layout for the whole stack.

    rec = RerunRecorder("t3dp", rrd_path="run.rrd")          # and/or spawn=True / connect_url=URL for a live viewer
    rec.raw_cloud(cloud_xyz_camera, T_base_camera, stamp_ns=t)  # decimated
    rec.policy_points(points_512, stamp_ns=t)
    rec.chunk(actions_16x7, stamp_ns=t, period_s=0.1)           # joint curves + end-effector path (FK)
    rec.joint_state(q_7, stamp_ns=t); rec.joint_command(q_7, stamp_ns=t)
    rec.instruction("Pick up ...", stamp_ns=t)
    rec.latency("policy_ms", 23.0, stamp_ns=t)
    rec.close()

Entities: ``world/camera/raw_points`` (camera frame under ``world/camera``'s transform), ``world/policy_points``,
``world/chunk/ee_path`` ([m, base_link]), ``chunk/<joint>`` (2-D curves: x = time from the observation [s],
y = target [rad] / [m]), ``commands/<joint>`` (a chunk's first action), ``arm/state/<joint>`` and
``arm/command/<joint>`` (measured joint state and the targets sent to the arm [rad] / gripper [m]),
``latency/<name>`` [ms] and ``reward`` (time series), ``instruction``, ``status``, ``estop`` and ``episode``
(text logs). Time line: ``stamp`` (sensor time, seconds).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from t3dp_core.robot import JOINT_NAMES


#: Where ``spawn=True`` streams: the viewer ``rerun`` starts listening on its default port.
SPAWN_URL = "rerun+http://127.0.0.1:9876/proxy"


class RecordingError(ValueError):
    """The recording cannot go where asked: the file cannot be written (its folder cannot be made, the path is a
    folder, ...), the viewer cannot be started, or the viewer URL is malformed."""


def default_blueprint() -> rrb.Blueprint:
    """Top: the 3-D scene [base_link] beside the chunk, the first action per chunk and the arm's state and sent
    commands; bottom: latency, reward and the text logs."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="scene (base_link)"),
                rrb.Vertical(
                    rrb.Spatial2DView(origin="chunk", name="predicted chunk: joint targets vs time [s]"),
                    rrb.TimeSeriesView(origin="commands", name="first action per chunk [rad, m]"),
                    rrb.TimeSeriesView(origin="arm", name="arm: measured state and sent commands [rad, m]"),
                ),
                column_shares=[3, 2],
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="latency", name="latency [ms]"),
                rrb.TimeSeriesView(origin="reward", name="reward"),
                rrb.TextLogView(origin="/", contents=["+ /instruction", "+ /status", "+ /estop", "+ /episode"],
                                name="instructions, status, e-stop, episode"),
                column_shares=[2, 1, 2],
            ),
            row_shares=[3, 1],
        ),
        collapse_panels=True,
    )


def _rerun_executable() -> str | None:
    """The ``rerun`` viewer next to this interpreter (a venv not on PATH), else None (search PATH)."""
    candidate = Path(sys.executable).with_name("rerun")
    return str(candidate) if candidate.is_file() else None


class RerunRecorder:
    """A Rerun recording stream with t3dp's entity layout; to a .rrd file and/or a live viewer."""

    def __init__(self, app_id: str = "t3dp", *, rrd_path: str | os.PathLike | None = None, spawn: bool = False,
                 connect_url: str | None = None, raw_decimation: int = 8) -> None:
        """``rrd_path``: write a ``.rrd`` file (its folder is made; an existing file is replaced); ``spawn``: start
        a viewer and stream to it, else ``connect_url``: stream to a running viewer. A file and a viewer may be
        combined. Raises ValueError without any output, :class:`RecordingError` when the file cannot be written, the
        viewer cannot be started or the URL is malformed."""
        if rrd_path is None and not spawn and connect_url is None:
            raise ValueError("RerunRecorder needs rrd_path, spawn=True or connect_url")
        self.stream = rr.RecordingStream(app_id)
        self.raw_decimation = max(1, int(raw_decimation))
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None
        sinks: list = []
        if self.rrd_path is not None:
            sinks.append(rr.FileSink(str(_writable(self.rrd_path))))
        if spawn:
            try:
                rr.spawn(connect=False, executable_path=_rerun_executable(), recording=self.stream)
            except RuntimeError as exc:
                raise RecordingError(f"cannot start the Rerun viewer: {exc}") from None
            sinks.append(rr.GrpcSink(SPAWN_URL))
        elif connect_url is not None:
            try:
                sinks.append(rr.GrpcSink(connect_url))
            except (RuntimeError, ValueError) as exc:
                raise RecordingError(f"cannot stream to the Rerun viewer at {connect_url}: {exc}") from None
        try:  # set_sinks, not save() then spawn(): each of those replaces the sinks before it
            self.stream.set_sinks(*sinks, default_blueprint=default_blueprint())
        except RuntimeError as exc:  # e.g. "Failed to create file: ..."
            raise RecordingError(f"cannot write the Rerun recording: {exc}") from None
        self.stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._camera_pose: tuple | None = None
        self._series_named: set[str] = set()

    def _at(self, stamp_ns: int) -> None:
        self.stream.set_time("stamp", duration=stamp_ns / 1e9)

    def raw_cloud(self, xyz_camera: np.ndarray, T_base_camera: np.ndarray, *, stamp_ns: int) -> None:  # noqa: N803
        """The raw cloud [m, camera optical frame], every ``raw_decimation``-th point."""
        self._at(stamp_ns)
        pose = (tuple(np.round(T_base_camera[:3, 3], 9)), tuple(np.round(T_base_camera[:3, :3].ravel(), 9)))
        if pose != self._camera_pose:
            self.stream.log("world/camera", rr.Transform3D(translation=T_base_camera[:3, 3], mat3x3=T_base_camera[:3, :3]), static=True)
            self._camera_pose = pose
        pts = np.asarray(xyz_camera)[:: self.raw_decimation]
        pts = pts[np.isfinite(pts).all(axis=1)]
        self.stream.log("world/camera/raw_points", rr.Points3D(pts, colors=(150, 150, 150), radii=0.0015))

    def policy_points(self, points: np.ndarray, *, stamp_ns: int) -> None:
        """The policy's 512 points [m, base_link]."""
        self._at(stamp_ns)
        self.stream.log("world/policy_points", rr.Points3D(points, colors=(255, 120, 0), radii=0.004))

    def workspace(self, lo, hi) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.stream.log("world/workspace", rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=(80, 160, 255)), static=True)

    def target(self, xyz, *, stamp_ns: int, label: str = "target") -> None:
        self._at(stamp_ns)
        self.stream.log("world/target", rr.Points3D([xyz], colors=(0, 200, 0), radii=0.01, labels=[label]))

    def chunk(self, actions: np.ndarray, *, stamp_ns: int, period_s: float, executed: int = 8) -> None:
        """A predicted chunk (H, 7): joint curves over the horizon and the FK end-effector path."""
        from t3dp_core.kinematics.piper import tool_position

        actions = np.asarray(actions, float)
        self._at(stamp_ns)
        t = np.arange(actions.shape[0]) * period_s
        for j, name in enumerate(JOINT_NAMES):
            self.stream.log(f"chunk/{name}", rr.LineStrips2D([np.stack([t, actions[:, j]], axis=1)], labels=[name]))
            self.stream.log(f"commands/{name}", rr.Scalars(actions[0, j]))
        path = tool_position(actions).reshape(-1, 3)
        self.stream.log("world/chunk/ee_path", rr.LineStrips3D([path], colors=(0, 180, 255), radii=0.002))
        self.stream.log("world/chunk/ee_executed", rr.Points3D(path[:executed], colors=(0, 90, 255), radii=0.004))

    def instruction(self, text: str, *, stamp_ns: int, level: str = "INFO") -> None:
        self._at(stamp_ns)
        self.stream.log("instruction", rr.TextLog(text, level=level))

    def latency(self, name: str, value_ms: float, *, stamp_ns: int) -> None:
        """One latency sample [ms] as ``latency/<name>``."""
        self._at(stamp_ns)
        self.stream.log(f"latency/{name}", rr.Scalars(float(value_ms)))

    def _joints(self, kind: str, q: np.ndarray, stamp_ns: int) -> None:
        q = np.asarray(q, float).reshape(-1)
        if q.size != len(JOINT_NAMES):
            raise ValueError(f"{kind}: need {len(JOINT_NAMES)} values ({', '.join(JOINT_NAMES)}), got {q.size}")
        self._at(stamp_ns)
        for name, value in zip(JOINT_NAMES, q):
            path = f"arm/{kind}/{name}"
            if path not in self._series_named:
                self.stream.log(path, rr.SeriesLines(names=f"{name} {kind}"), static=True)
                self._series_named.add(path)
            self.stream.log(path, rr.Scalars(float(value)))

    def joint_state(self, q: np.ndarray, *, stamp_ns: int) -> None:
        """The measured joint state (JOINT_NAMES order: [rad], gripper opening [m]) as ``arm/state/<joint>``."""
        self._joints("state", q, stamp_ns)

    def joint_command(self, q: np.ndarray, *, stamp_ns: int) -> None:
        """Targets sent to the arm (JOINT_NAMES order: [rad], gripper [m]) as ``arm/command/<joint>``."""
        self._joints("command", q, stamp_ns)

    def reward(self, value: float, *, stamp_ns: int) -> None:
        """The dense reward of a control step (twin recordings) as ``reward``."""
        self._at(stamp_ns)
        self.stream.log("reward", rr.Scalars(float(value)))

    def status(self, text: str, *, stamp_ns: int) -> None:
        """A ``<node>: <level>: <reason>`` status line; its level becomes the text log's level."""
        parts = text.split(": ", 2)
        level = parts[1].upper() if len(parts) == 3 and parts[1].upper() in _TEXT_LEVELS else "INFO"
        self._at(stamp_ns)
        self.stream.log("status", rr.TextLog(text, level=level))

    def estop(self, engaged: bool, *, stamp_ns: int) -> None:
        """An e-stop message: engaged (WARN) or released (INFO)."""
        self._at(stamp_ns)
        self.stream.log("estop", rr.TextLog("e-stop engaged" if engaged else "e-stop released", level="WARN" if engaged else "INFO"))

    def episode(self, text: str, *, stamp_ns: int) -> None:
        """An episode's metadata (JSON text) as ``episode``."""
        self._at(stamp_ns)
        self.stream.log("episode", rr.TextLog(text))

    def close(self) -> None:
        """Flush everything to the sinks and detach them; :class:`RecordingError` when a viewer could not be reached
        (the file sink, if any, is complete)."""
        try:
            self.stream.flush()
        except RuntimeError as exc:  # e.g. "gRPC has been unable to connect for 6s, uri: ..."
            self.stream.disconnect()
            raise RecordingError(f"the Rerun viewer could not be reached: {exc}") from None
        self.stream.disconnect()

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: Rerun's text log levels (a status line's level is matched against them).
_TEXT_LEVELS = frozenset({"CRITICAL", "ERROR", "WARN", "INFO", "DEBUG", "TRACE"})


def _writable(path: Path) -> Path:
    """``path`` with its folder made; :class:`RecordingError` when that fails or ``path`` is a folder."""
    if path.is_dir():
        raise RecordingError(f"cannot write the Rerun recording {path}: it is a folder")
    existing = next(p for p in path.parents if p.exists())
    if not existing.is_dir():
        raise RecordingError(f"cannot write the Rerun recording {path}: {existing} is a file, not a folder")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecordingError(f"cannot write the Rerun recording {path}: cannot make its folder ({exc.strerror or exc})") from None
    if not os.access(path.parent, os.W_OK):
        raise RecordingError(f"cannot write the Rerun recording {path}: its folder is not writable")
    return path
