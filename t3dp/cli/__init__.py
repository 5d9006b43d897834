"""``t3dp``: one entry point, a subcommand per concern.

    t3dp --help
    t3dp data info demos.zarr
    t3dp bench preprocess --json

Each subcommand module under ``t3dp.cli`` exposes ``register(subparsers)``; it adds its parser and sets
``func`` to a handler returning an exit code. Heavy imports happen inside handlers so ``--help`` is instant.
Failures print one line ``t3dp: error: <reason>`` and exit non-zero.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import NoReturn

#: Subcommand modules, in ``--help`` order. New issues add their module here.
COMMAND_MODULES: tuple[str, ...] = ("demo", "data", "train", "bundle", "bag", "bench", "calib", "sim", "experiment", "up", "viz")


class CommandError(RuntimeError):
    """A user-facing failure: printed as one line, exit code 1."""


class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's error convention: a bad argument (an unknown task, variant or preset among the
    choices, a missing option) is one line ``t3dp: error: <subcommand>: <reason>`` and exit code 1, not argparse's
    usage block and exit 2. Subcommand parsers inherit it (``add_subparsers`` uses the parent's class)."""

    def error(self, message: str) -> NoReturn:
        self.exit(1, f"t3dp: error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="t3dp", description="T3DP: language-conditioned point-cloud diffusion policy on ROS 2 and the PiPer.")
    parser.add_argument("--version", action="version", version="t3dp 0.1.0")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(f"t3dp.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("t3dp: interrupted", file=sys.stderr)
        return 130
    except (CommandError, ValueError, FileNotFoundError, OSError) as exc:
        print(f"t3dp: error: {exc}", file=sys.stderr)
        return 1
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] not in ROS_MODULES:
            raise
        print(f"t3dp: error: ROS 2 is not importable ({exc.name}): source /opt/ros/jazzy/setup.bash on a robot with "
              "apt ROS 2, or install the PyPI wheels with pip install -e '.[ros]' (make does)", file=sys.stderr)
        return 1


#: Top-level modules that come with ROS 2 (apt, or the [ros] extra's wheels).
ROS_MODULES = frozenset({"rclpy", "rcl_interfaces", "builtin_interfaces", "std_msgs", "std_srvs", "sensor_msgs",
                         "trajectory_msgs", "rosgraph_msgs", "diagnostic_msgs", "geometry_msgs"})


if __name__ == "__main__":
    sys.exit(main())
