"""Declaring node parameters with descriptors, and validating them when a lifecycle node configures.

Each node lists its parameters as :class:`ParamSpec` values, declares them in ``__init__`` (so that
``--ros-args -p`` / ``--params-file`` overrides apply) and reads them in ``on_configure`` with
:func:`read_parameters`, which checks every value and raises one :class:`ParameterValidationError` naming
every bad parameter. The node logs that message and returns ``FAILURE``: a bad value makes *configure* fail
with a reason instead of crashing the process.

Parameters are declared with ``dynamic_typing=True`` so that ``-p control_rate_hz:=10`` (an integer for a
float parameter) does not abort the process at declaration; the checkers below coerce ints to floats and
reject everything else at configure time. A change made while the node runs (``ros2 param set``) is checked
at once and refused with its reason when invalid; values are read once per ``on_configure``: to apply a valid
change, ``cleanup`` then ``configure`` again.

    SPECS = (ParamSpec("control_rate_hz", 10.0, "command rate [Hz]", check=as_float(lo=1.0, hi=200.0)),)
    declare_parameters(node, SPECS)
    values = read_parameters(node, SPECS)      # {'control_rate_hz': 10.0} or ParameterValidationError
"""

from __future__ import annotations

import dataclasses

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from rcl_interfaces.msg import ParameterDescriptor

from t3dp_core.config import Bounds, field_docs, field_rule
from t3dp_core.robot import DRIVER_JOINT_NAMES

ParamValue = bool | int | float | str
Checker = Callable[[Any], Any]


class ParameterValidationError(ValueError):
    """One or more parameters hold invalid values (the message names each one and why)."""


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter: name, default, description (with units) and a checker returning the clean value.

    ``check`` receives the raw value and returns the value to use or raises ``ValueError`` with a reason.
    ``constraints`` is shown to users in the descriptor (``additional_constraints``); when empty, the
    checker's own description is used.
    """

    name: str
    default: ParamValue
    description: str
    check: Checker | None = None
    constraints: str = ""

    def descriptor(self) -> ParameterDescriptor:
        return ParameterDescriptor(
            name=self.name,
            description=self.description,
            additional_constraints=self.constraints or getattr(self.check, "__doc__", None) or "",
            dynamic_typing=True,
        )


def declare_parameters(node: Any, specs: Iterable[ParamSpec], *, validate: Callable[[dict[str, Any]], Any] | None = None) -> None:
    """Declare every spec on ``node`` (an rclpy Node) with its default and descriptor, and refuse later changes
    that fail their checker (``ros2 param set`` answers with the reason; the old value stays).

    ``validate`` receives the full set of checked values a change would give (the node's config dataclass built
    from them, e.g. :class:`t3dp_core.deploy.bridge.BridgeConfig`) and raises ``ValueError`` for combinations the
    single checkers cannot see; it runs at set time, as configure runs it.
    """
    specs = tuple(specs)
    for spec in specs:
        node.declare_parameter(spec.name, spec.default, spec.descriptor())
    by_name = {s.name: s for s in specs}

    def on_set(params: list) -> Any:
        from rcl_interfaces.msg import SetParametersResult

        values = {s.name: node.get_parameter(s.name).value for s in specs}
        for p in params:
            if p.name in by_name:
                values[p.name] = p.value
        try:
            checked = check_values(values, specs)
            if validate is not None:
                validate(checked)
        except (TypeError, ValueError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)


def check_values(values: dict[str, Any], specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """Run the checkers on ``values`` (missing names take their defaults); ROS-free for tests."""
    out: dict[str, Any] = {}
    problems: list[str] = []
    for spec in specs:
        raw = values.get(spec.name, spec.default)
        try:
            out[spec.name] = spec.check(raw) if spec.check is not None else raw
        except (TypeError, ValueError) as exc:
            problems.append(f"{spec.name}={raw!r}: {exc}")
    if problems:
        raise ParameterValidationError("invalid parameters: " + "; ".join(problems))
    return out


#: Parameters rclpy itself reads from a node's overrides (never ours to refuse).
ROS_OWNED = ("use_sim_time", "start_type_description_service")
ROS_OWNED_PREFIXES = ("qos_overrides.",)


def unknown_names(given: Iterable[str], specs: Sequence[ParamSpec]) -> list[str]:
    """One problem per name in ``given`` (a params file's or ``-p``'s) that no spec declares, with the nearest
    declared name: ``max_step_radd`` -> "unknown parameter 'max_step_radd' (did you mean 'max_step_rad'?)"."""
    from t3dp_core.config import unknown_keys

    ours = [g for g in given if g not in ROS_OWNED and not str(g).startswith(ROS_OWNED_PREFIXES)]
    return unknown_keys(ours, [s.name for s in specs], kind="parameter")


def read_parameters(node: Any, specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """Current values of ``specs`` on ``node``, checked (raises :class:`ParameterValidationError`).

    Also refuses overrides for names no spec declares (a misspelled key in a params file or ``-p`` would
    otherwise be ignored silently by rclpy, and the default used instead)."""
    overrides = getattr(node, "_parameter_overrides", {})  # rclpy keeps the node's -p / --params-file values here
    problems = unknown_names(overrides, specs)
    if problems:
        raise ParameterValidationError("invalid parameters: " + "; ".join(problems))
    return check_values({s.name: node.get_parameter(s.name).value for s in specs}, specs)


# ------------------------------------------------------------------------------------------------ checkers
def _describe(checker: Checker, text: str) -> Checker:
    checker.__doc__ = text
    return checker


def within(bounds: Bounds, *, integer: bool) -> Checker:
    """A finite number (an integer if ``integer``; ints accepted for a float) within ``bounds`` (a config field's
    :class:`Bounds`, or those of :func:`as_float` / :func:`as_int`): the one numeric checker."""
    kind = "integer" if integer else "number"

    def check(value: Any) -> int | float:
        if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
            raise ValueError(f"must be {'an integer' if integer else 'a number'}, got {type(value).__name__}")
        v = int(value) if integer else float(value)
        if not math.isfinite(v):
            raise ValueError("must be finite")
        if v not in bounds:
            raise ValueError(f"must be {bounds.describe()}")
        return v

    return _describe(check, f"{kind} {bounds.describe()}")


def from_field(config: Any, name: str) -> ParamSpec:
    """The parameter for field ``name`` of the config dataclass instance ``config``: its default, the check that
    the field's :func:`~t3dp_core.config.bounded` / :func:`~t3dp_core.config.among` metadata gives (one definition
    of each range: the dataclass refuses the same values on construction) and the description its class
    docstring gives (:func:`~t3dp_core.config.field_docs`). The range reaches ``ros2 param describe`` as the
    descriptor's constraints text, not as a ROS ``floating_point_range``: rclpy refuses an out-of-range ``-p``
    value while declaring (the process dies) instead of letting configure fail with a reason.

    Raises:
        ValueError: the field carries no range or choices, or its class docstring does not describe it.
    """
    description = field_docs(type(config)).get(name)
    if description is None:
        raise ValueError(f"{type(config).__name__}.{name} is not described in its class docstring ('{name}: ...')")
    default = getattr(config, name)
    rule = field_rule(type(config), name)
    if isinstance(rule, Bounds):
        check = within(rule, integer=isinstance(default, int))
    elif rule is not None:
        check = one_of(rule)
    else:
        raise ValueError(f"{type(config).__name__}.{name} has no range or choices (bounded / among)")
    return ParamSpec(name, default, description, check=check)


def params_from_config(config: Any) -> tuple[ParamSpec, ...]:
    """:func:`from_field` for every field of the config dataclass instance ``config`` that has a range or choices
    (a field without one, such as ``BridgeConfig.joint_names``, is not a node parameter), in field order: a new
    field of the config is a parameter of the node at once (and ``config/params.yaml`` must list it)."""
    return tuple(from_field(config, f.name) for f in dataclasses.fields(config) if field_rule(type(config), f.name) is not None)


def as_float(*, lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> Checker:
    """A finite number (ints accepted) within [lo, hi] (``lo_open``: strictly above ``lo``): :func:`within`."""
    return within(Bounds(lo, hi, lo_open), integer=False)


def as_int(*, lo: int | None = None, hi: int | None = None) -> Checker:
    """An integer within [lo, hi]: :func:`within`."""
    return within(Bounds(lo, hi), integer=True)


def as_bool() -> Checker:
    """A boolean."""

    def check(value: Any) -> bool:
        if not isinstance(value, bool):
            raise ValueError(f"must be a boolean, got {type(value).__name__}")
        return value

    return _describe(check, "boolean")


def one_of(choices: Iterable[str]) -> Checker:
    """A string among ``choices``."""
    options = tuple(choices)

    def check(value: Any) -> str:
        if not isinstance(value, str) or value not in options:
            raise ValueError(f"must be one of {', '.join(options)}")
        return value

    return _describe(check, "one of " + ", ".join(options))


#: The ``driver_joint_names`` parameter of every node that reads or writes the driver's JointState (one
#: definition): which names the driver uses (:data:`t3dp_core.robot.DRIVER_JOINT_NAMES`).
DRIVER_JOINT_NAMES_PARAM = ParamSpec("driver_joint_names", "piper_ros",
                                     "the driver's joint names: piper_ros (joint1..6 + gripper) | piper_ros_2024 (joint0..6)",
                                     check=one_of(DRIVER_JOINT_NAMES))


def non_empty_string() -> Checker:
    """A non-empty string."""

    def check(value: Any) -> str:
        if not isinstance(value, str) or not value.strip():
            raise ValueError("must be a non-empty string")
        return value.strip()

    return _describe(check, "non-empty string")


def existing_file(*, allow_empty: bool = False) -> Checker:
    """Path of an existing file (``~`` expanded); returned as a :class:`Path` (``None`` for ``""`` with
    ``allow_empty``: the node decides what unset means)."""

    def check(value: Any) -> Path | None:
        if allow_empty and value == "":
            return None
        if not isinstance(value, str) or not value:
            raise ValueError("must be a file path")
        path = Path(os.path.expanduser(value))
        if not path.is_file():
            raise ValueError(f"no such file: {path}")
        return path

    return _describe(check, "path of an existing file")


_TOPIC = re.compile(r"^/?[A-Za-z_~][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")


def topic_name(*, forbidden: Iterable[str] = ()) -> Checker:
    """A valid ROS topic name, none of ``forbidden`` (compared without a leading '/')."""
    banned = {f.strip("/") for f in forbidden}

    def check(value: Any) -> str:
        if not isinstance(value, str) or not _TOPIC.match(value):
            raise ValueError("must be a valid ROS topic name")
        if value.strip("/") in banned:
            raise ValueError(f"must not be {', '.join('/' + b for b in sorted(banned))}")
        return value

    return _describe(check, "ROS topic name" + (f" other than {', '.join('/' + b for b in sorted(banned))}" if banned else ""))


__all__ = [
    "ParamSpec",
    "ParameterValidationError",
    "as_bool",
    "as_float",
    "as_int",
    "from_field",
    "params_from_config",
    "within",
    "check_values",
    "declare_parameters",
    "existing_file",
    "non_empty_string",
    "one_of",
    "read_parameters",
    "topic_name",
]
