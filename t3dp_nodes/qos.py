"""QoS profiles of the t3dp graph, one per row of ``shared/design/graph.md``.

Every node takes its profiles from here so that publishers and subscribers of one topic always agree.

| profile | reliability | durability | history | used for |
|---|---|---|---|---|
| :data:`SENSOR_DATA` | best effort | volatile | keep last 1 | camera cloud in, ``/t3dp/points`` out |
| :data:`JOINT_STATES` | best effort | volatile | keep last 20 | ``/joint_states_single`` in (200 Hz) |
| :data:`LATCHED` | reliable | transient local | keep last 1 | instruction, embedding, e-stop |
| :data:`ACTION_CHUNK` | reliable | volatile | keep last 1 | ``/t3dp/action_chunk`` |
| :data:`JOINT_COMMAND` | reliable | volatile | keep last 1 | ``/joint_ctrl_single`` out |
| :data:`OBSERVATION` | reliable | volatile | keep last 1 | ``/t3dp/observation`` |
| :data:`STATUS` | reliable | volatile | keep last 50 | ``/t3dp/status`` |

Compatibility notes (DDS request/offer rules):

* A best-effort subscription connects to reliable and best-effort publishers alike, which is why the camera
  cloud and the joint states are *subscribed* best effort: realsense-ros publishes its cloud reliable, the twin
  may publish best effort, and both connect.
* Depth 1 on the camera cloud keeps the newest frame only: a slow preprocessing step then works on the freshest
  cloud instead of a queue of old ones. Joint states use depth 20 (>= 10: bursts at 200 Hz are not dropped when
  Python stalls).
* A transient-local subscription does *not* match a volatile publisher, and a reliable one does not match a
  best-effort publisher. Operators publish the e-stop and instructions with whatever their tool uses
  (``ros2 topic pub`` and rqt: reliable volatile; a pedal node or Foxglove may publish best effort; a latched
  publisher: transient local), so these inputs are subscribed several times, each subscription matching a kind of
  publisher (:data:`ESTOP_SUBSCRIPTIONS`, :data:`INSTRUCTION_SUBSCRIPTIONS`): the latched one gives a late
  subscriber the last sample, the volatile ones match every other publisher. A publisher matched by two of them is
  delivered twice; both handlers are idempotent (pressing a pressed e-stop, embedding the same instruction).
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def _profile(*, reliable: bool, depth: int, latched: bool = False) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


#: Camera clouds and ``/t3dp/points``: best effort, newest only.
SENSOR_DATA: QoSProfile = _profile(reliable=False, depth=1)
#: ``/joint_states_single`` subscriptions (the driver publishes at 200 Hz).
JOINT_STATES: QoSProfile = _profile(reliable=False, depth=20)
#: Reliable + transient local, depth 1: the last sample reaches late subscribers.
LATCHED: QoSProfile = _profile(reliable=True, depth=1, latched=True)
#: ``/t3dp/action_chunk``: reliable, only the newest chunk matters.
ACTION_CHUNK: QoSProfile = _profile(reliable=True, depth=1)
#: ``/joint_ctrl_single``: what the AgileX driver subscribes with (reliable, depth 1).
JOINT_COMMAND: QoSProfile = _profile(reliable=True, depth=1)
#: ``/t3dp/observation`` (perception -> policy): reliable, newest only.
OBSERVATION: QoSProfile = _profile(reliable=True, depth=1)
#: ``/t3dp/status``: reliable with room for a burst of reasons.
STATUS: QoSProfile = _profile(reliable=True, depth=50)
#: Operator inputs from default-QoS tools: reliable, volatile.
OPERATOR_RELIABLE: QoSProfile = _profile(reliable=True, depth=10)
#: Operator inputs from best-effort publishers (this subscription matches every publisher).
OPERATOR_BEST_EFFORT: QoSProfile = _profile(reliable=False, depth=10)
#: ``/t3dp/estop``: from any publisher, latched ones included (a bridge started after the press still sees it).
ESTOP_SUBSCRIPTIONS: tuple[QoSProfile, ...] = (LATCHED, OPERATOR_RELIABLE, OPERATOR_BEST_EFFORT)
#: ``/t3dp/instruction``: latched publishers (the documented ``ros2 topic pub -w 1 --qos-durability
#: transient_local``) and default-QoS ones.
INSTRUCTION_SUBSCRIPTIONS: tuple[QoSProfile, ...] = (LATCHED, OPERATOR_RELIABLE)

__all__ = ["ACTION_CHUNK", "ESTOP_SUBSCRIPTIONS", "INSTRUCTION_SUBSCRIPTIONS", "JOINT_COMMAND", "JOINT_STATES", "LATCHED",
           "OBSERVATION", "OPERATOR_BEST_EFFORT", "OPERATOR_RELIABLE", "SENSOR_DATA", "STATUS"]
