"""``main()`` of every node: init, build, (configure + activate a lifecycle node unless ``autostart`` is
false), spin until Ctrl-C / external shutdown, tear down. Exit code 1 when the node cannot start."""

from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.node import Node


def run_node(make_node: Callable[[], Node], *, name: str, args: list[str] | None = None, threads: int = 1,
             lifecycle: bool = True, startup_errors: tuple[type[BaseException], ...] = (ValueError, OSError)) -> int:
    """Run one node; ``threads`` > 1 uses a MultiThreadedExecutor (for nodes with several callback groups)."""
    rclpy.init(args=args)
    try:
        node = make_node()
    except startup_errors as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    executor = MultiThreadedExecutor(num_threads=threads) if threads > 1 else SingleThreadedExecutor()
    executor.add_node(node)
    code = 0
    try:
        if lifecycle and node.get_parameter("autostart").value:
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                code = 1
            elif node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
                code = 1
        if code == 0:
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return code
