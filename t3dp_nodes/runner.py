"""What every t3dp node shares.

- :class:`ReleasingNode`: a lifecycle node whose ``on_cleanup`` and ``on_shutdown`` both free what
  ``on_configure`` made, through one ``_release()`` (ros2/demos style).
- :func:`make_executor`: the executor the nodes run under (single-threaded unless asked).
- :func:`run_node`: ``main()`` of every node: init, build, (configure + activate a lifecycle node unless
  ``autostart`` is false), spin until Ctrl-C / external shutdown, tear down. Exit code 1 when it cannot start.
"""

from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.node import Node


class ReleasingNode(LifecycleNode):
    """Lifecycle node whose cleanup and shutdown transitions both call ``self._release()``.

    ``destroy_node`` first calls ``self._stop_workers()`` (default: nothing), so that a node's worker thread
    (:mod:`t3dp_nodes.coalesce`) has finished before its publishers go away, also when a process is torn
    down without the lifecycle transitions (Ctrl-C, the end of ``t3dp up``).
    """

    def _release(self) -> None:
        raise NotImplementedError

    def _stop_workers(self) -> None:
        """Stop the node's worker threads (subclasses with workers override)."""

    def destroy_node(self) -> None:
        self._stop_workers()
        super().destroy_node()

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return super().on_shutdown(state)


def make_executor(threads: int = 1, *, context=None):
    """A SingleThreadedExecutor (``threads`` 1, what every t3dp node uses) or a MultiThreadedExecutor.

    The nodes do their long work in worker threads (:mod:`t3dp_nodes.coalesce`) and keep every callback
    short, so one executor thread serves them; Jazzy's MultiThreadedExecutor busy-waits (see that module).
    """
    if threads < 1:
        raise ValueError(f"executor threads must be >= 1, got {threads}")
    return MultiThreadedExecutor(num_threads=threads, context=context) if threads > 1 else SingleThreadedExecutor(context=context)


def run_node(make_node: Callable[[], Node], *, name: str, args: list[str] | None = None, threads: int = 1,
             lifecycle: bool = True, startup_errors: tuple[type[BaseException], ...] = (ValueError, OSError)) -> int:
    """Run one node under :func:`make_executor` (``threads``)."""
    rclpy.init(args=args)
    try:
        node = make_node()
    except startup_errors as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    executor = make_executor(threads)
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
