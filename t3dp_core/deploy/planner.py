"""The policy side of deployment, without ROS: observation history, replan gate, embedding check, inference.

:class:`PolicyLogic` is what the policy node (:mod:`t3dp_nodes.policy_node`) and the twin evaluator
(:mod:`t3dp_sim.evaluate`) run: observations in (``t3dp_core.observation.Observation``: 512 points [m,
``base_link``] + the 7-value state, stamped [ns]), the instruction embedding in, one action chunk out per plan.
:func:`chunk_rows` is the one place that decides which rows of a predicted sequence form the published chunk;
the bridge (:mod:`t3dp_core.deploy.bridge`) executes its first ``n_execute`` points.

Chunk layout
    ``horizon`` (16) points [rad x6, m] in ``JOINT_NAMES`` order; point k is the target for the observation's
    stamp + k control periods. With ``first_point="current"`` (DP3's execution) point 0 is the action for the
    current observation step (index ``n_obs_steps - 1`` of the predicted sequence, whose first rows lie in the
    past as training pads them) and the tail repeats the last predicted action; ``"sequence"`` publishes the raw
    predicted sequence.

Replan gate
    A new chunk is planned only for an observation at least ``replan_every - lead`` control periods (default
    the bundle's ``n_action_steps``, 8) after the last planned one, less half a period of stamp jitter: DP3's
    execute-8-then-replan, since the bridge executes 8 points of each chunk. Observations in between only
    enter the history. A stamp at or before the last one (time went backwards: a bag loop, a restarted twin)
    clears the history and the gate.

Planning ahead (``lead_steps``)
    A chunk reaches the bridge ``latency`` after its observation (inference and transport), and the bridge
    executes the point due at each tick (its ``"timed"`` schedule), so the points that fell due meanwhile are
    skipped. Planning ``lead`` periods before the current chunk's executable points run out makes the next one
    arrive in time: no idle tick at a chunk boundary. ``lead_steps=-1`` (the default) takes ``lead`` from the
    measured latency (:meth:`PolicyLogic.release`): the median (:data:`LEAD_PERCENTILE`) of the last
    :data:`LEAD_WINDOW` chunks, rounded up to whole periods, at most ``replan_every - 1``; 0 before the first.

Consistency between chunks (``consistency``, ``consistency_on``)
    A diffusion policy's chunks can disagree where the demonstrations leave a choice (above all when to close the
    gripper): a chunk planned just after the gripper closed may open it again. At the robot's latency (one
    period) this was most of the grasps lost on the dev split, and replanning more often than the bundle's
    ``n_action_steps`` made the arm dither between choices (session 15, ``docs/results.md``: replanning every 4
    periods placed 7 %, every period 0 %, against 57 % at 8). With ``consistency`` c > 0 each chunk is sampled by
    inpainting toward the previous chunk's prediction for the same times (:func:`consistency_guide`, after
    real-time chunking, Black et al. 2025): the rows in the past or due before the new chunk can arrive
    (``lead``) with weight c, the rest of the overlap with weights fading from c toward 0, the times the previous
    chunk did not predict free. ``consistency_on="gripper"`` (default) pulls only the gripper opening, so the arm
    still corrects toward what the new observation shows; ``"all"`` pulls every joint (grasps as kept, but
    placements came out less precise). A new instruction, a hold or a backwards time jump start over unguided.

History
    ``n_obs_steps`` (2) observations: the newest and the one nearest to ``obs_spacing_ms`` before it (-1 = the
    bundle's spacing, ``obs_stride`` control periods, as it was trained; 0 = simply the previous observation); when
    none lies within half a spacing of that time the newest is repeated, as training pads episode starts.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, Sequence

import numpy as np

from t3dp_core.config import among, bounded, check_fields
from t3dp_core.deploy.embedding import InstructionEmbedding
from t3dp_core.observation import Observation
from t3dp_core.robot import ACTION_DIM, JOINT_NAMES

NS_PER_MS = 1_000_000
NS_PER_S = 1_000_000_000
#: Chunks whose latency sets the automatic lead (``lead_steps=-1``).
LEAD_WINDOW = 20
#: The percentile of their latencies that sets it: the median. A chunk slower than the lead costs one idle tick
#: (the arm holds its last command); a lead raised by rare slow chunks would replan every 6 periods instead of 7
#: for good, and these policies lose their grasps when replanned more often than their ``n_action_steps``
#: (session 15: ``t3dp demo``'s 40-160 ms made a 90th-percentile lead 2).
LEAD_PERCENTILE = 50.0

FirstPoint = Literal["current", "sequence"]
FIRST_POINTS: tuple[str, ...] = ("current", "sequence")
ConsistencyOn = Literal["gripper", "all"]
CONSISTENCY_ON: tuple[str, ...] = ("gripper", "all")
OnRefusal = Literal["hold", "keep"]
ON_REFUSAL: tuple[str, ...] = ("hold", "keep")


@dataclass(frozen=True, kw_only=True)
class PlannerConfig:
    """Planner settings (the policy node's parameters of the same names; checked on construction).

    max_observation_age_ms: observations older than this on the caller's clock are refused [ms]; 0 = off.
    obs_spacing_ms: wanted spacing of the observation history [ms]; -1 = the bundle's (its control period times
        its ``obs_stride``: what it was trained on), 0 = consecutive observations.
    first_point: ``"current"`` (point 0 = the current step's action, DP3 execution) or ``"sequence"``.
    replan_every: plan a new chunk every N control periods; -1 = the bundle's ``n_action_steps``, 1 = every
        observation.
    lead_steps: plan the next chunk this many control periods before the current one runs out; -1 = from the
        measured latency (see the module doc), 0 = DP3's replanning after the last executed point.
    seed: DDIM noise seed of every chunk; -1 = fresh noise for each chunk.
    consistency: how strongly each chunk is pulled toward the previous one over their overlap, 0 .. 1 (0 = off,
        independent chunks as in DP3; see the module doc).
    consistency_on: what is pulled: ``"gripper"`` (the default: the opening, the discrete choice that flips
        between chunks) or ``"all"`` (every joint).
    on_refusal: what a refused embedding (another encoder) or a rejected instruction does: ``"hold"`` (the
        default) drops the instruction in force and answers every observation with a hold chunk (its own state
        repeated: the arm stops) until a valid one arrives; ``"keep"`` goes on with the previous instruction.
    """

    max_observation_age_ms: float = bounded(500.0, lo=0.0, hi=60_000.0)
    obs_spacing_ms: float = bounded(-1.0, lo=0.0, hi=10_000.0, special=(-1.0,))
    first_point: FirstPoint = among("current", FIRST_POINTS)
    replan_every: int = bounded(-1, lo=1, hi=64, special=(-1,))
    lead_steps: int = bounded(-1, lo=-1, hi=63)
    seed: int = bounded(0, lo=-1, hi=2**31 - 1)
    consistency: float = bounded(1.0, lo=0.0, hi=1.0)
    consistency_on: ConsistencyOn = among("gripper", CONSISTENCY_ON)
    on_refusal: OnRefusal = among("hold", ON_REFUSAL)

    def __post_init__(self) -> None:
        check_fields(self)


def chunk_rows(sequence: np.ndarray, *, n_obs_steps: int, first_point: FirstPoint = "current") -> np.ndarray:
    """The published chunk (horizon, D) of a predicted sequence (horizon, D) (see the module doc)."""
    seq = np.asarray(sequence)
    if first_point == "sequence":
        return seq
    horizon = seq.shape[0]
    idx = np.minimum(np.arange(horizon) + (n_obs_steps - 1), horizon - 1)
    return seq[idx]


def consistency_guide(previous: np.ndarray, previous_stamp_ns: int, stamp_ns: int, *, period_ns: int, n_obs_steps: int,
                      lead: int, strength: float, on: ConsistencyOn = "all") -> tuple[np.ndarray, np.ndarray] | None:
    """The inpainting guide of a sequence predicted for ``stamp_ns`` from the one predicted for
    ``previous_stamp_ns`` [ns] (both (horizon, D) predicted sequences; row i is the action for
    stamp + (i - (n_obs_steps - 1)) control periods).

    Returns ``(actions, weights)``: (horizon, D) the previous sequence's actions for the same times (NaN where it
    has none) and (horizon,) weights: ``strength`` for the rows before the current step + ``lead`` (the past and
    what falls due before the new chunk can arrive), then over the rest of the overlap the soft mask of
    real-time chunking, w = strength c (e^c - 1) / (e - 1) with c falling linearly from m / (m + 1) to 1 / (m + 1)
    over its m rows, and 0 where the previous sequence ends; with ``on="gripper"`` the weights are (horizon, D),
    0 for every column but the last (the gripper opening). None when the two do not overlap or ``strength`` is 0.
    """
    previous = np.asarray(previous, dtype=np.float64)
    horizon = previous.shape[0]
    shift = int(round((int(stamp_ns) - int(previous_stamp_ns)) / period_ns))
    if strength <= 0.0 or not 0 < shift < horizon:
        return None
    rows = np.arange(horizon)
    covered = rows + shift < horizon
    actions = np.full_like(previous, np.nan)
    actions[covered] = previous[rows[covered] + shift]
    frozen = covered & (rows < n_obs_steps - 1 + max(int(lead), 0))
    soft = covered & ~frozen
    weights = np.zeros(horizon)
    weights[frozen] = 1.0
    m = int(soft.sum())
    if m:
        c = (m - np.arange(m)) / (m + 1.0)
        weights[soft] = c * np.expm1(c) / np.expm1(1.0)
    weights = weights * float(strength)
    if on == "gripper":
        per_joint = np.zeros(previous.shape)
        per_joint[:, -1] = weights
        return actions, per_joint
    return actions, weights


class PlannerError(RuntimeError):
    """Base of the planner's refusals (no chunk for this observation)."""


class EmbeddingRefusedError(PlannerError):
    """An embedding was computed by another text side (fingerprint) or has the wrong size."""


class StaleObservationError(PlannerError):
    """An observation is older than ``max_observation_age_ms`` on the caller's clock."""


class NoConditionError(PlannerError):
    """The bundle is conditioned on language but no accepted embedding arrived yet."""


class NonFiniteActionError(PlannerError):
    """The policy returned NaN/inf actions (never published)."""


class InferenceError(PlannerError):
    """``predict`` raised or returned a chunk of the wrong shape."""


class Predictor(Protocol):
    """What the logic needs of a :class:`t3dp_core.bundle.PolicyBundle` (tests may pass a fake)."""

    fingerprint: str

    def predict(self, obs_history: Sequence[Any], condition: np.ndarray | None, *, seed: int | None = None,
                guide: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray: ...


@dataclass(frozen=True)
class ChunkResult:
    """One computed chunk: ``positions`` (horizon, 7) [rad x6, m] in JOINT_NAMES order, published as is."""

    positions: np.ndarray
    stamp_ns: int
    inference_ms: float
    history_stamps_ns: tuple[int, ...]
    #: Why this is a hold chunk (the observation's state repeated: the arm stops where it is), or None.
    hold: str | None = None


@dataclass
class PolicyStats:
    """Counters and latencies since configure (latencies: the last ``keep`` values) [ms]."""

    received: int = 0
    chunks: int = 0
    skipped: int = 0
    stale: int = 0
    refused_embeddings: int = 0
    no_condition: int = 0
    holds: int = 0
    non_finite: int = 0
    errors: int = 0
    inference_ms: deque = field(default_factory=lambda: deque(maxlen=10_000))
    graph_ms: deque = field(default_factory=lambda: deque(maxlen=10_000))

    def summary(self) -> dict[str, Any]:
        def pct(values: deque, q: float) -> float | None:
            return float(np.percentile(np.asarray(values), q)) if values else None

        return {
            "received": self.received,
            "chunks": self.chunks,
            "skipped": self.skipped,
            "stale": self.stale,
            "refused_embeddings": self.refused_embeddings,
            "no_condition": self.no_condition,
            "holds": self.holds,
            "non_finite": self.non_finite,
            "errors": self.errors,
            "inference_p50_ms": pct(self.inference_ms, 50),
            "inference_p99_ms": pct(self.inference_ms, 99),
            "graph_p50_ms": pct(self.graph_ms, 50),
            "graph_p99_ms": pct(self.graph_ms, 99),
        }


class PolicyLogic:
    """Observation history, embedding check and one inference; ROS-free and thread-safe.

    Args:
        bundle: the loaded bundle (``fingerprint``, ``config``, ``predict``, ``control_period_s``).
        config: the planner settings (:class:`PlannerConfig`; the robot's defaults when omitted).
        control_period_s: spacing of the chunk's points [s]; default the bundle's.
    """

    def __init__(self, bundle: Any, *, config: PlannerConfig | None = None, control_period_s: float | None = None) -> None:
        config = config or PlannerConfig()
        period = float(bundle.control_period_s if control_period_s is None else control_period_s)
        if not period > 0:
            raise ValueError(f"control_period_s must be > 0 [s], got {period}")
        self.bundle = bundle
        self.config = config
        cfg = bundle.config
        self.n_obs_steps = int(cfg.n_obs_steps)
        self.horizon = int(cfg.horizon)
        self.cond_dim = int(cfg.cond_dim)
        self.control_period_s = period
        self.max_age_ns = int(config.max_observation_age_ms * NS_PER_MS)
        spacing_s = period * int(cfg.obs_stride) if config.obs_spacing_ms < 0 else config.obs_spacing_ms / 1e3
        self.spacing_ns = int(round(spacing_s * NS_PER_S))
        self.seed = None if config.seed < 0 else int(config.seed)
        self.first_point = config.first_point
        self.replan_steps = int(cfg.n_action_steps) if config.replan_every < 0 else max(1, int(config.replan_every))
        self.lead = 0 if config.lead_steps < 0 else min(int(config.lead_steps), self.replan_steps - 1)
        self._last_planned_ns: int | None = None
        #: (stamp being planned, the plan and the guide before it) from :meth:`take_pending` until its chunk is
        #: released (:meth:`release`), or None; :meth:`_withdraw_plan` restores them when no chunk goes out
        self._planning: tuple[int, int | None, tuple[np.ndarray, int] | None] | None = None
        self.stats = PolicyStats()
        self._lock = threading.Lock()
        self._history: deque[Observation] = deque()
        self._pending: Observation | None = None
        self._embedding: InstructionEmbedding | None = None
        self._hold_reason: str | None = None
        self._period_ns = int(round(period * NS_PER_S))
        #: the last predicted sequence and its observation's stamp (``consistency``), or None: start unguided
        self._previous: tuple[np.ndarray, int] | None = None

    @property
    def replan_ns(self) -> int:
        """The replan gate [ns]: ``replan_steps - lead`` control periods, less half a period."""
        steps = self.replan_steps - self.lead
        # Half a period of slack: camera stamps jitter around the control grid.
        return int(round((steps - 0.5) * self.control_period_s * NS_PER_S)) if steps > 1 else 0

    # inputs --------------------------------------------------------------------------------------------
    @property
    def needs_condition(self) -> bool:
        return self.cond_dim > 0

    @property
    def embedding(self) -> InstructionEmbedding | None:
        return self._embedding

    def on_embedding(self, emb: InstructionEmbedding) -> None:
        """Accept ``emb`` or raise :class:`EmbeddingRefusedError`; on a refusal the instruction in force is
        dropped and the arm holds (``on_refusal="hold"``) or kept (``"keep"``)."""
        problem = None
        if emb.fingerprint != self.bundle.fingerprint:
            problem = (f"embedding refused: fingerprint {emb.fingerprint} differs from the bundle's {self.bundle.fingerprint} "
                       f"(computed by another text encoder / variant; instruction {emb.instruction!r})")
        elif emb.vector.size != self.cond_dim:
            problem = f"embedding refused: {emb.vector.size} values but the policy expects cond_dim {self.cond_dim}"
        if problem is not None:
            with self._lock:
                self.stats.refused_embeddings += 1
            self.clear_condition(problem)
            raise EmbeddingRefusedError(problem)
        with self._lock:
            if self._embedding is None or self._embedding.instruction != emb.instruction \
                    or not np.array_equal(self._embedding.vector, emb.vector):
                self._previous = None  # another instruction: its first chunk owes the old plan nothing
            self._embedding = emb
            self._hold_reason = None

    def clear_condition(self, reason: str) -> None:
        """The instruction in force is no longer valid (rejected by the language side, or a refused embedding):
        with ``on_refusal="hold"`` every plan is a hold chunk until a valid embedding arrives."""
        if self.config.on_refusal != "hold":
            return
        with self._lock:
            if self._embedding is None and self._hold_reason is None:
                return  # no instruction in force: nothing moves, the planner waits for one (no chunk)
            self._embedding = None
            self._hold_reason = reason
            self._previous = None
            self._last_planned_ns = None  # the next observation is planned at once: the arm stops now

    @property
    def hold_reason(self) -> str | None:
        """Why the planner answers with hold chunks (a refused or rejected instruction), or None."""
        return self._hold_reason

    def _age_problem(self, stamp_ns: int, now_ns: int) -> str | None:
        """Why an observation stamped ``stamp_ns`` is too old at ``now_ns`` [ns], or None."""
        age = int(now_ns) - int(stamp_ns)
        if self.max_age_ns > 0 and age > self.max_age_ns:
            return f"{age / NS_PER_MS:.0f} ms old (limit {self.max_age_ns / NS_PER_MS:g} ms)"
        return None

    def _require_fresh(self, obs: Observation, now_ns: int) -> None:
        """Raise :class:`StaleObservationError` (counted in ``stats.stale``) when ``obs`` is too old at ``now_ns``."""
        problem = self._age_problem(obs.stamp_ns, now_ns)
        if problem is not None:
            with self._lock:
                self.stats.stale += 1
            raise StaleObservationError(f"observation stale: {problem}")

    def on_observation(self, obs: Observation, now_ns: int) -> None:
        """Keep ``obs`` in the history and make it the pending one (a pending one not yet taken is skipped).

        Raises :class:`StaleObservationError` (the observation is not kept).
        """
        with self._lock:
            self.stats.received += 1
        self._require_fresh(obs, now_ns)
        with self._lock:
            if self._history and obs.stamp_ns <= self._history[-1].stamp_ns:
                self._history.clear()  # time went backwards (bag loop, restarted camera): start over
                self._last_planned_ns = None
                self._planning = None
                self._previous = None
            self._history.append(obs)
            keep_ns = max(self.spacing_ns, 1) * (self.n_obs_steps + 1)
            while len(self._history) > self.n_obs_steps and obs.stamp_ns - self._history[0].stamp_ns > keep_ns:
                self._history.popleft()
            while len(self._history) > 64:
                self._history.popleft()
            if self._last_planned_ns is not None and obs.stamp_ns - self._last_planned_ns < self.replan_ns:
                return  # the current chunk is still being executed: history only
            if self._pending is not None:
                self.stats.skipped += 1
            self._pending = obs

    def would_plan(self, stamp_ns: int) -> bool:
        """Whether an observation stamped ``stamp_ns`` would be planned for (the replan gate alone).

        The twin evaluator renders only the observations the planner reads: those it would plan for and the
        ones its history picks before them.
        """
        with self._lock:
            return self._last_planned_ns is None or int(stamp_ns) - self._last_planned_ns >= self.replan_ns \
                or int(stamp_ns) <= self._last_planned_ns

    @property
    def has_pending(self) -> bool:
        """Whether an observation waits to be planned for."""
        with self._lock:
            return self._pending is not None

    def take_pending(self) -> tuple[Observation, list[Observation], InstructionEmbedding | None] | None:
        """(newest observation, history for predict, embedding) and clear the pending slot; None if empty.

        The observation counts as planned from here on (observations arriving while its chunk is computed
        are kept in the history only); :meth:`infer` and :meth:`release` withdraw that when no chunk goes out.
        """
        with self._lock:
            obs = self._pending
            self._pending = None
            if obs is None:
                return None
            self._planning = (int(obs.stamp_ns), self._last_planned_ns, self._previous)
            self._last_planned_ns = int(obs.stamp_ns)
            return obs, self._select_history(obs), self._embedding

    def _withdraw_plan(self, stamp_ns: int) -> None:
        """No chunk goes out for the observation stamped ``stamp_ns``: the next observation may be planned for at
        once, and the next chunk is guided by the one before (what the bridge has). Call with the lock held."""
        planning, self._planning = self._planning, None
        if planning is None or planning[0] != stamp_ns:
            return
        if self._last_planned_ns == stamp_ns:
            self._last_planned_ns = planning[1]
        if self._previous is not None and self._previous[1] == stamp_ns:
            self._previous = planning[2]

    def _select_history(self, newest: Observation) -> list[Observation]:
        older = [o for o in self._history if o.stamp_ns < newest.stamp_ns]
        chosen = [newest]
        for k in range(1, self.n_obs_steps):
            if self.spacing_ns == 0:
                pick = older[-k] if len(older) >= k else None
            else:
                target = newest.stamp_ns - k * self.spacing_ns
                pick = min(older, key=lambda o: abs(o.stamp_ns - target), default=None)
                if pick is not None and abs(pick.stamp_ns - target) > self.spacing_ns // 2:
                    pick = None
            chosen.insert(0, pick if pick is not None else chosen[0])
        return chosen

    # inference ----------------------------------------------------------------------------------------
    def infer(self, obs: Observation, history: list[Observation], embedding: InstructionEmbedding | None,
              now_ns: int) -> ChunkResult:
        """One chunk for ``obs`` (see the module doc); raises a :class:`PlannerError` subclass. Hand the chunk
        to the bridge only after :meth:`release` accepts it."""
        try:
            result = self._infer(obs, history, embedding, now_ns)
        except Exception:
            with self._lock:
                self._withdraw_plan(int(obs.stamp_ns))
            raise
        with self._lock:  # the next chunk waits until this one is executed (unless time went backwards since)
            if not self._history or self._history[-1].stamp_ns >= obs.stamp_ns:
                self._last_planned_ns = int(obs.stamp_ns)
        return result

    def _infer(self, obs: Observation, history: list[Observation], embedding: InstructionEmbedding | None,
               now_ns: int) -> ChunkResult:
        self._require_fresh(obs, now_ns)
        condition = None
        if self.needs_condition:
            if embedding is None and self._hold_reason is not None:
                with self._lock:
                    self.stats.holds += 1
                    self._previous = None
                state = np.asarray(obs.state, dtype=np.float64)
                return ChunkResult(positions=np.repeat(state[None], self.horizon, axis=0), stamp_ns=int(obs.stamp_ns),
                                   inference_ms=0.0, history_stamps_ns=(int(obs.stamp_ns),), hold=self._hold_reason)
            if embedding is None:
                with self._lock:
                    self.stats.no_condition += 1
                raise NoConditionError("no chunk: waiting for an instruction embedding")
            condition = embedding.vector
        with self._lock:
            previous, lead = self._previous, self.lead
        guide = None
        if previous is not None and self.config.consistency > 0.0:
            guide = consistency_guide(previous[0], previous[1], int(obs.stamp_ns), period_ns=self._period_ns,
                                      n_obs_steps=self.n_obs_steps, lead=lead, strength=self.config.consistency,
                                      on=self.config.consistency_on)
        extra = {} if guide is None else {"guide": guide}
        t0 = time.perf_counter()
        try:
            seq = np.asarray(self.bundle.predict(history, condition, seed=self.seed, **extra), dtype=np.float64)
        except (RuntimeError, ValueError) as exc:
            with self._lock:
                self.stats.errors += 1
            if "invalid chunk" in str(exc):  # the bundle's own NaN/shape guard
                with self._lock:
                    self.stats.non_finite += 1
                raise NonFiniteActionError(f"chunk not published: {exc}") from exc
            raise InferenceError(f"predict failed ({type(exc).__name__}): {exc}") from exc
        inference_ms = (time.perf_counter() - t0) * 1e3
        if seq.shape != (self.horizon, ACTION_DIM):
            with self._lock:
                self.stats.errors += 1
            raise InferenceError(f"predict returned shape {seq.shape}, expected ({self.horizon}, {ACTION_DIM})")
        if not np.all(np.isfinite(seq)):
            bad = sorted({JOINT_NAMES[j] for j in np.argwhere(~np.isfinite(seq))[:, 1]})
            with self._lock:
                self.stats.non_finite += 1
            raise NonFiniteActionError(f"chunk not published: the policy returned NaN/inf for {', '.join(bad)}")
        positions = chunk_rows(seq, n_obs_steps=self.n_obs_steps, first_point=self.first_point)
        with self._lock:
            self.stats.inference_ms.append(inference_ms)
            self._previous = (seq, int(obs.stamp_ns))
        return ChunkResult(positions=positions, stamp_ns=int(obs.stamp_ns), inference_ms=inference_ms,
                           history_stamps_ns=tuple(int(o.stamp_ns) for o in history))

    def release(self, result: ChunkResult, now_ns: int) -> float:
        """Hand ``result`` to the bridge at ``now_ns`` (the caller's clock) [ns]: returns its latency from the
        observation [ms], counted in ``stats`` (``chunks``, ``graph_ms``) and, with ``lead_steps=-1``, setting the
        lead (the module doc).

        Raises :class:`StaleObservationError` (counted in ``stats.stale``) when the observation went stale while
        the chunk was computed (a slow inference; a twin's episode reset skips 2 s of sim time). The chunk must
        then not be sent, and the planner forgets it was planned: the next observation is planned for at once,
        and the next chunk is guided (``consistency``) by the chunk the bridge has, not by this one.
        """
        stamp = int(result.stamp_ns)
        problem = self._age_problem(stamp, now_ns)
        with self._lock:
            if problem is not None:
                self.stats.stale += 1
                self._withdraw_plan(stamp)
                raise StaleObservationError(f"chunk not published: its observation was {problem} by the time "
                                            "the chunk was computed")
            if self._planning is not None and self._planning[0] == stamp:
                self._planning = None  # out: it stands
            graph_ms = (int(now_ns) - stamp) / NS_PER_MS
            self.stats.chunks += 1
            self.stats.graph_ms.append(graph_ms)
            if self.config.lead_steps < 0:
                recent = list(itertools.islice(reversed(self.stats.graph_ms), LEAD_WINDOW))  # not a copy of all 10,000
                periods = float(np.percentile(recent, LEAD_PERCENTILE)) / (self.control_period_s * 1e3)
                self.lead = int(min(max(np.ceil(periods - 1e-6), 0), self.replan_steps - 1))
        return graph_ms


__all__ = [
    "CONSISTENCY_ON",
    "ChunkResult",
    "EmbeddingRefusedError",
    "FIRST_POINTS",
    "InferenceError",
    "LEAD_PERCENTILE",
    "LEAD_WINDOW",
    "NoConditionError",
    "NonFiniteActionError",
    "PlannerConfig",
    "PlannerError",
    "PolicyLogic",
    "PolicyStats",
    "Predictor",
    "StaleObservationError",
    "chunk_rows",
    "consistency_guide",
]
