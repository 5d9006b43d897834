"""The planner and the bridge composed for a synchronous caller: one call per control period.

On the robot the two run in separate nodes (``policy`` and ``piper_bridge``) and meet over
``/t3dp/action_chunk``; the twin evaluator (:mod:`t3dp_sim.evaluate`) runs them here, on the sim clock,
with the same classes and the robot's default settings, so every number it reports comes from the path the
robot runs: the planner's history, replan gate and chunk rows, then the bridge's limits, max step, watchdog
and enable.

Per control period the caller passes the measured joint state and, when it rendered one, the observation
(both stamped ``now_ns``, the sim clock [ns]); :meth:`ExecutionLoop.step` returns the command to send or
``None`` (hold: the arm servos to the last command it received, as the PiPer driver does). A joint state the
bridge refuses (outside the position limits by more than its tolerance, NaN, the wrong size) is what the bridge
node makes of it: reported (``LoopStep.state_rejected``), and for an impossible reading the bridge holds, dropping
its motion, until a reading within the limits comes; the loop goes on.

    loop = ExecutionLoop.for_bundle(bundle, planner=PlannerConfig(seed=7))
    loop.start(embedding)                      # enable the bridge, hand over the instruction
    out = loop.step(state=q, now_ns=t, observation=obs)
    target = out.command.positions if out.command is not None else last_target

Equivalence with the graph: a chunk's ``time_from_start`` is k control periods from 0 (what
:func:`t3dp_nodes.codecs.chunk_to_msg` publishes) and its stamp is the observation's, so the bridge
validates and executes it exactly as the bridge node would. ``latency_steps`` d > 0 hands each chunk to the
bridge d control periods after its observation instead of at once (the graph's camera-to-chunk latency, which
the twin's clock otherwise does not see), and tells the planner so (:meth:`PolicyLogic.release`, as the
policy node does), so the planner's lead and the bridge's timed schedule run as on the robot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from t3dp_core.deploy.bridge import BridgeConfig, BridgeLogic, Command, HoldReason, StateRejectedError, make_chunk
from t3dp_core.deploy.embedding import InstructionEmbedding
from t3dp_core.deploy.planner import ChunkResult, PlannerConfig, PlannerError, PolicyLogic
from t3dp_core.observation import Observation


class LoopConfigError(ValueError):
    """The bridge settings do not fit the bundle (chunk length, control rate)."""


@dataclass(frozen=True)
class LoopStep:
    """What one control period produced.

    command: the command sent (None: hold, see ``hold_reason``).
    chunk: the chunk planned this period, if any.
    refusal: the planner's refusal this period (no chunk), if any: a :class:`PlannerError`.
    state_rejected: why the bridge refused this period's joint state, if it did (:class:`StateRejectedError`).
    """

    command: Command | None
    chunk: ChunkResult | None = None
    refusal: PlannerError | None = None
    hold_reason: HoldReason | None = None
    state_rejected: str | None = None


def bridge_config_for(bundle) -> BridgeConfig:
    """The robot's bridge defaults at ``bundle``'s control rate."""
    return BridgeConfig(control_rate_hz=1.0 / float(bundle.control_period_s))


class ExecutionLoop:
    """:class:`PolicyLogic` feeding :class:`BridgeLogic` on one clock (see the module doc)."""

    def __init__(self, planner: PolicyLogic, bridge: BridgeLogic, *, latency_steps: int = 0) -> None:
        if not 0 <= int(latency_steps) <= 64:
            raise LoopConfigError(f"latency_steps must be in 0 .. 64 control periods, got {latency_steps}")
        period_s = 1.0 / bridge.config.control_rate_hz
        if abs(period_s - planner.control_period_s) > 1e-6:
            raise LoopConfigError(f"the bridge runs at {bridge.config.control_rate_hz:g} Hz but the bundle's control period "
                                  f"is {planner.control_period_s:g} s")
        if bridge.config.substeps != 1:
            raise LoopConfigError(f"the loop steps once per control period; a bridge with substeps {bridge.config.substeps} "
                                  "would interpolate between ticks that never come (substeps is for the bridge node)")
        if bridge.config.chunk_length != planner.horizon:
            raise LoopConfigError(f"the bridge expects chunks of {bridge.config.chunk_length} points but the bundle's "
                                  f"horizon is {planner.horizon}")
        self.planner = planner
        self.bridge = bridge
        self._period_ns = bridge.config.period_ns
        self.latency_ns = int(latency_steps) * self._period_ns
        self._in_flight: list[ChunkResult] = []  # planned, not yet handed to the bridge (latency_steps > 0)

    @classmethod
    def for_bundle(cls, bundle, *, planner: PlannerConfig | None = None, bridge: BridgeConfig | None = None,
                   latency_steps: int = 0) -> ExecutionLoop:
        """A loop over ``bundle`` with the robot's defaults (``planner`` / ``bridge`` override them); the bridge's
        control rate is the bundle's."""
        return cls(PolicyLogic(bundle, config=planner), BridgeLogic(bridge or bridge_config_for(bundle)),
                   latency_steps=latency_steps)

    def start(self, embedding: InstructionEmbedding | None = None) -> None:
        """Hand over the instruction (required unless the bundle is unconditioned) and enable the bridge."""
        if embedding is not None:
            self.planner.on_embedding(embedding)
        ok, msg = self.bridge.set_enabled(True)
        if not ok:
            raise RuntimeError(msg)

    def needs_observation(self, stamp_ns: int) -> bool:
        """Whether an observation stamped ``stamp_ns`` would be read: planned for, or an older entry of the history
        of one planned up to ``n_obs_steps - 1`` spacings later (one control period for spacing 0, where the
        history is simply the previous observations). Steps for which this is False need not be rendered."""
        spacing = self.planner.spacing_ns or self._period_ns
        return any(self.planner.would_plan(int(stamp_ns) + k * spacing) for k in range(self.planner.n_obs_steps))

    def step(self, *, state: np.ndarray, now_ns: int, observation: Observation | None = None) -> LoopStep:
        """One control period at ``now_ns`` [ns]: the joint state to the bridge, the observation (if any) to the
        planner, a new chunk (if planned) to the bridge, then the bridge's tick."""
        now_ns = int(now_ns)
        state_rejected = None
        try:
            self.bridge.on_joint_state(state, now_ns)
        except StateRejectedError as exc:  # as the bridge node: reported, and the bridge holds on an impossible one
            state_rejected = str(exc)
        chunk, refusal = None, None
        if observation is not None:
            try:
                self.planner.on_observation(observation, now_ns)
                item = self.planner.take_pending()
                if item is not None:
                    chunk = self.planner.infer(*item, now_ns=now_ns)
            except PlannerError as exc:
                refusal = exc.with_traceback(None)  # kept in the result: no frames (a cycle through the caller's)
            if chunk is not None:
                self._in_flight.append(chunk)
        while self._in_flight and now_ns - self._in_flight[0].stamp_ns >= self.latency_ns:
            sent = self._in_flight.pop(0)
            try:  # what the policy node does before it publishes
                self.planner.release(sent, now_ns)
            except PlannerError as exc:
                refusal = exc.with_traceback(None)
                continue
            self.bridge.on_chunk(make_chunk(sent.positions, stamp_ns=sent.stamp_ns,
                                            control_rate_hz=self.bridge.config.control_rate_hz, first_at_zero=True),
                                 now_ns)
        command = self.bridge.tick(now_ns)
        return LoopStep(command=command, chunk=chunk, refusal=refusal, state_rejected=state_rejected,
                        hold_reason=None if command is not None else self.bridge.hold_reason)


__all__ = ["ExecutionLoop", "LoopConfigError", "LoopStep", "bridge_config_for"]
