"""The graph topics that bags carry (names and types from :mod:`t3dp_core.graph`, defined there once)."""

from __future__ import annotations

from t3dp_core.graph import (
    CLOUD,
    EPISODE,
    INSTRUCTION,
    JOINT_COMMANDS,
    JOINT_STATES,
    MESSAGE_TYPES,
    REWARD,
    ROBOT_COMMAND_TOPICS,
)

#: Twin recordings also carry ``REWARD`` (the dense reward of each control step) and ``EPISODE`` (metadata, JSON).
TOPICS: dict[str, str] = {name: MESSAGE_TYPES[name] for name in (CLOUD, JOINT_STATES, JOINT_COMMANDS, INSTRUCTION, REWARD, EPISODE)}

__all__ = ["CLOUD", "EPISODE", "INSTRUCTION", "JOINT_COMMANDS", "JOINT_STATES", "REWARD", "ROBOT_COMMAND_TOPICS", "TOPICS"]
