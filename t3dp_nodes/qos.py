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
* A transient-local subscription does *not* match a volatile publisher. Publishers of ``/t3dp/instruction`` and
  ``/t3dp/estop`` must therefore use :data:`LATCHED` too (as the graph table says); late subscribers then get the
  last sample.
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

__all__ = ["ACTION_CHUNK", "JOINT_COMMAND", "JOINT_STATES", "LATCHED", "OBSERVATION", "SENSOR_DATA", "STATUS"]
