"""Topic names and types of the deployment graph (``../shared/design/graph.md``) that bags carry."""

from __future__ import annotations

CLOUD = "/camera/camera/depth/color/points"
JOINT_STATES = "/joint_states_single"
JOINT_COMMANDS = "/joint_ctrl_single"
INSTRUCTION = "/t3dp/instruction"
#: Twin recordings only: the dense reward [1] of each control step and the episode's metadata (JSON).
REWARD = "/t3dp/reward"
EPISODE = "/t3dp/episode"

#: Topics that move the arm (the driver's command input): replaying one bypasses the bridge (no enable, e-stop,
#: clamps or watchdog), so ``t3dp bag play`` never publishes them unless asked by name.
ROBOT_COMMAND_TOPICS: frozenset[str] = frozenset({JOINT_COMMANDS})

TOPICS: dict[str, str] = {
    CLOUD: "sensor_msgs/msg/PointCloud2",
    JOINT_STATES: "sensor_msgs/msg/JointState",
    JOINT_COMMANDS: "sensor_msgs/msg/JointState",
    INSTRUCTION: "std_msgs/msg/String",
    REWARD: "std_msgs/msg/Float32",
    EPISODE: "std_msgs/msg/String",
}
