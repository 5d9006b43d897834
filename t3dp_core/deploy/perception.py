"""The cloud / joint-state pairing of the perception node, without ROS: each cloud is preprocessed
(:class:`t3dp_core.pointcloud.CloudPreprocessor`, the same code as the training data's) and paired with the newest
joint state within ``max_state_age_ms`` of its stamp into an :class:`t3dp_core.observation.Observation`.

Rate (``max_rate_hz``, :meth:`PerceptionLogic.admit`): clouds are processed at most this often, by their header
stamps. The policy acts at its control rate (10 Hz, the rate its training frames were sampled at), while a D435i
streams 30 fps: preprocessing every cloud costs three times the CPU for observations the policy never reads, and on
a 2-core machine that CPU is taken from the policy's chunk. A cloud is admitted when it is stamped at least 0.9 /
``max_rate_hz`` after the last admitted one (the 10 % absorbs stamp jitter), so a 30 fps camera gives every third
cloud and a 10 Hz twin every cloud; a camera rate that is not a multiple of ``max_rate_hz`` gives the next lower
rate (15 fps at 10 Hz: 7.5 Hz). A stamp before the last admitted one (time went backwards) is admitted and
restarts the count.

The node (``t3dp_nodes.perception_node``) adapts it to messages; the twin evaluator pairs its own renders.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from t3dp_core.observation import Observation
from t3dp_core.pointcloud import CloudBuffer, CloudPreprocessor, ProcessedCloud
from t3dp_core.robot import STATE_DIM

NS_PER_MS = 1_000_000


class StaleStateError(ValueError):
    """No joint state lies within ``max_state_age_ms`` of the cloud stamp."""


@dataclass(frozen=True)
class PerceptionResult:
    """One processed cloud: ``cloud`` always, ``observation`` when a joint state paired, else ``state_problem``."""

    cloud: ProcessedCloud
    stamp_ns: int
    observation: Observation | None
    state_problem: StaleStateError | None


#: Largest |joint state stamp - cloud stamp| paired by default [ms] (the perception node's ``max_state_age_ms``).
DEFAULT_MAX_STATE_AGE_MS = 100.0
#: Clouds processed at most this often by default [Hz]: the policy's control rate (the perception node's
#: ``max_rate_hz``; module doc, "Rate").
DEFAULT_MAX_RATE_HZ = 10.0
#: The share of the period a cloud's stamp may fall short of and still be admitted (stamp jitter).
RATE_TOLERANCE = 0.1


class PerceptionLogic:
    """Pairs clouds with joint states and runs the preprocessor; ROS-free.

    ``max_state_age_ms``: largest |joint state stamp - cloud stamp| accepted [ms].
    ``max_rate_hz``: clouds admitted at most this often, by their stamps [Hz]; 0 = every cloud (module doc, "Rate").
    ``history_s``: how much joint-state history is kept [s] (states older than the newest by more are dropped).
    ``seed``: FPS start seed (the same for every cloud, as in training data construction).
    """

    def __init__(
        self,
        preprocessor: CloudPreprocessor,
        *,
        max_state_age_ms: float = DEFAULT_MAX_STATE_AGE_MS,
        max_rate_hz: float = 0.0,
        history_s: float = 2.0,
        seed: int = 0,
    ) -> None:
        if not max_state_age_ms > 0:
            raise ValueError(f"max_state_age_ms must be > 0, got {max_state_age_ms}")
        if not 0.0 <= max_rate_hz < float("inf"):
            raise ValueError(f"max_rate_hz must be >= 0 [Hz] (0 = every cloud), got {max_rate_hz}")
        self.max_rate_hz = float(max_rate_hz)
        self.min_spacing_ns = int(round((1.0 - RATE_TOLERANCE) * 1e9 / max_rate_hz)) if max_rate_hz > 0 else 0
        self._last_admitted_ns: int | None = None
        #: Clouds :meth:`admit` turned away (above ``max_rate_hz``).
        self.throttled = 0
        self.preprocessor = preprocessor
        self.max_state_age_ns = int(max_state_age_ms * NS_PER_MS)
        self.history_ns = int(history_s * 1e9)
        self.seed = int(seed)
        self._states: deque[tuple[int, np.ndarray]] = deque()
        # Joint states (200 Hz) arrive in the executor thread, concurrently with a cloud being processed in the
        # node's worker thread.
        self._lock = threading.Lock()

    def on_joint_state(self, positions: np.ndarray, stamp_ns: int) -> None:
        """A measured state (7,) in JOINT_NAMES order [rad x6, m] with its header stamp [ns]."""
        q = np.asarray(positions, dtype=np.float64).reshape(-1)
        if q.size != STATE_DIM or not np.all(np.isfinite(q)):
            raise ValueError(f"joint state must be {STATE_DIM} finite values")
        stamp_ns = int(stamp_ns)
        with self._lock:
            if self._states and stamp_ns < self._states[-1][0]:
                self._states.clear()  # time went backwards (bag loop, twin reset): start over
            self._states.append((stamp_ns, q))
            while self._states and stamp_ns - self._states[0][0] > self.history_ns:
                self._states.popleft()

    @property
    def num_states(self) -> int:
        """Joint states currently kept for pairing."""
        return len(self._states)

    def pair(self, stamp_ns: int) -> tuple[int, np.ndarray]:
        """(stamp, state) of the joint state a cloud stamped ``stamp_ns`` pairs with: the newest at or before the
        cloud's stamp, as the dataset pairs them (:mod:`t3dp_core.bags.to_dataset`), else the first after it;
        either within ``max_state_age_ms``. (Not simply the newest: a state 20 ms after the cloud is the arm
        somewhere else, and the policies react to sub-milliradian differences of joints the demonstrations
        barely moved - session 15, ``docs/results.md``.)"""
        with self._lock:
            states = list(self._states)
        if not states:
            raise StaleStateError("no joint state received yet")
        before = [s for s in states if s[0] <= stamp_ns]
        after = [s for s in states if s[0] > stamp_ns]
        for t, q in ([before[-1]] if before else []) + ([after[0]] if after else []):
            if abs(t - stamp_ns) <= self.max_state_age_ns:
                return t, q
        nearest = min(states, key=lambda s: abs(s[0] - stamp_ns))[0]
        dt_ms = (nearest - stamp_ns) / NS_PER_MS
        side = "after" if dt_ms > 0 else "before"
        raise StaleStateError(
            f"no joint state within {self.max_state_age_ns / NS_PER_MS:g} ms of the cloud stamp "
            f"(nearest is {abs(dt_ms):.0f} ms {side} it)"
        )

    def admit(self, stamp_ns: int) -> bool:
        """Whether a cloud stamped ``stamp_ns`` [ns] is processed under ``max_rate_hz`` (module doc, "Rate"); an
        admitted stamp becomes the one the next is measured from, a turned-away one counts in ``throttled``."""
        stamp_ns = int(stamp_ns)
        with self._lock:
            last = self._last_admitted_ns
            if self.min_spacing_ns and last is not None and 0 <= stamp_ns - last < self.min_spacing_ns:
                self.throttled += 1
                return False
            self._last_admitted_ns = stamp_ns
            return True

    def on_cloud(self, cloud: CloudBuffer) -> PerceptionResult:
        """Preprocess ``cloud`` (raises a ``CloudError`` subclass for bad clouds) and pair a joint state."""
        processed = self.preprocessor(cloud, seed=self.seed)
        try:
            t_state, q = self.pair(cloud.stamp_ns)
        except StaleStateError as exc:
            # without its traceback: the traceback's frames link back (f_back) to the caller's frame, which holds
            # this result, a cycle that kept every unpaired cloud (6 MB from the twin) alive until the cyclic
            # garbage collector ran: perception's RSS swung by 100 MB in a twin run with episode resets
            return PerceptionResult(processed, cloud.stamp_ns, None, exc.with_traceback(None))
        obs = Observation(points=processed.points, state=q, stamp_ns=cloud.stamp_ns, state_stamp_ns=t_state)
        return PerceptionResult(processed, cloud.stamp_ns, obs, None)


__all__ = ["DEFAULT_MAX_RATE_HZ", "PerceptionLogic", "PerceptionResult", "RATE_TOLERANCE", "StaleStateError"]
