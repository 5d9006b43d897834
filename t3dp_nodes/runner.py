"""What every t3dp node shares.

- :class:`ReleasingNode`: a lifecycle node whose ``on_cleanup`` and ``on_shutdown`` both free what
  ``on_configure`` made, through one ``_release()`` (ros2/demos style).
- :class:`WorkerNode`: a :class:`ReleasingNode` whose inputs (subscriptions + one newest-wins worker thread)
  live from activate to deactivate: perception and the policy.
- :func:`make_executor`: the executor the nodes run under (single-threaded unless asked).
- :func:`run_node`: ``main()`` of every node: the node allocator settings (:data:`t3dp_core.runtime.NODE`: a
  camera cloud's buffers reuse heap blocks instead of page-faulting fresh memory, and free memory is released every
  5 s: :func:`release_memory_periodically`), init, build, (configure + activate a lifecycle node unless
  ``autostart`` is false), spin until Ctrl-C / external shutdown, tear down. Exit code 1 when it cannot start.
- :data:`EXIT_HOOKS`: called when :func:`run_node` ends, before the node is destroyed (``t3dp up``'s child
  entry, :mod:`t3dp_nodes.supervisor`, writes the node's exit report with one).
"""

from __future__ import annotations

import sys
from typing import Any, Callable

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.node import Node

from t3dp_core.runtime import NODE, AllocatorSettings, release_free_memory, tune_allocator
from t3dp_nodes.coalesce import LatestWorker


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


class WorkerNode(ReleasingNode):
    """A :class:`ReleasingNode` whose long work runs in one :class:`LatestWorker` fed by its subscriptions.

    on_activate turns the publishers on, then makes the worker (:meth:`_make_worker`) and then the
    subscriptions (:meth:`_make_subscriptions`); on_deactivate, cleanup, shutdown and ``destroy_node`` destroy
    the subscriptions and stop the worker, which finishes an item it is processing. ``process`` checks
    :attr:`_stopping` before it publishes, so nothing computed for an item goes out once deactivation began.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._subs: list = []
        self._worker: LatestWorker | None = None

    def _make_worker(self) -> LatestWorker:
        raise NotImplementedError

    def _make_subscriptions(self) -> list:
        raise NotImplementedError

    @property
    def _stopping(self) -> bool:
        """True when no worker runs or it is being stopped: publish nothing more."""
        worker = self._worker
        return worker is None or worker.stopping

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_activate(state)  # publishers on first, then the inputs
        if ret != TransitionCallbackReturn.SUCCESS:
            return ret
        self._destroy_inputs()
        self._worker = self._make_worker()
        self._subs = self._make_subscriptions()
        return ret

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._destroy_inputs()
        return super().on_deactivate(state)

    def _destroy_inputs(self) -> None:
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        self._stop_workers()

    def _stop_workers(self) -> None:
        if self._worker is not None:
            self._worker.stop()
            self._worker = None


def make_executor(threads: int = 1, *, context=None):
    """A SingleThreadedExecutor (``threads`` 1, what every t3dp node uses) or a MultiThreadedExecutor.

    The nodes do their long work in worker threads (:mod:`t3dp_nodes.coalesce`) and keep every callback
    short, so one executor thread serves them; Jazzy's MultiThreadedExecutor busy-waits (see that module).
    """
    if threads < 1:
        raise ValueError(f"executor threads must be >= 1, got {threads}")
    return MultiThreadedExecutor(num_threads=threads, context=context) if threads > 1 else SingleThreadedExecutor(context=context)


def release_memory_periodically(node: Node, settings: AllocatorSettings = NODE) -> Any:
    """A timer on ``node`` (steady clock: it runs also while ``/clock`` is paused) that calls
    :func:`t3dp_core.runtime.release_free_memory` every ``settings.release_period_s``; None when that is None."""
    if settings.release_period_s is None:
        return None
    from rclpy.clock import Clock, ClockType

    return node.create_timer(settings.release_period_s, release_free_memory, clock=Clock(clock_type=ClockType.STEADY_TIME))


#: ``hook(node, exit_code)`` for each entry, when :func:`run_node` ends: after the executor stopped and before the
#: node is destroyed (``node`` is None when it could not be made). A hook's exception is printed, never raised.
EXIT_HOOKS: list[Callable[[Node | None, int], None]] = []


def _run_exit_hooks(node: Node | None, code: int) -> None:
    for hook in list(EXIT_HOOKS):
        try:
            hook(node, code)
        except Exception as exc:  # noqa: BLE001 - the node's teardown goes on
            print(f"exit hook {getattr(hook, '__name__', hook)!r} failed: {exc!r}", file=sys.stderr)


def _clean_stop(node: Node | None) -> int:
    """Ctrl-C during start-up: exit hooks with code 0, the node (if made) destroyed, rclpy shut down; exit 0."""
    _run_exit_hooks(node, 0)
    if node is not None:
        node.destroy_node()
    rclpy.try_shutdown()
    return 0


def run_node(make_node: Callable[[], Node], *, name: str, args: list[str] | None = None, threads: int = 1,
             lifecycle: bool = True, startup_errors: tuple[type[BaseException], ...] = (ValueError, OSError)) -> int:
    """Run one node under :func:`make_executor` (``threads``).

    Start-up problems are one line on stderr and exit code 1: a params file rclpy cannot parse, ``startup_errors``
    raised while making the node, a failed configure or activate (its reason is logged by the node)."""
    from rclpy._rclpy_pybind11 import RCLError

    tune_allocator(NODE)
    try:
        if not rclpy.ok():  # a promoted spare's context exists already (t3dp_nodes.supervisor.join_graph)
            rclpy.init(args=args)
    except RCLError as exc:  # e.g. "Couldn't parse params file: '--params-file x.yaml'. Error: ... near line 3"
        print(f"{name}: error: {str(exc).split(', at /')[0]}", file=sys.stderr)
        _run_exit_hooks(None, 1)
        return 1
    try:
        node = make_node()
    except startup_errors as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        _run_exit_hooks(None, 1)
        rclpy.try_shutdown()
        return 1
    except KeyboardInterrupt:  # Ctrl-C while the node was still starting (it may already be in the graph): a clean stop
        return _clean_stop(None)
    except RCLError:
        if rclpy.ok():
            raise
        # Ctrl-C reached rclpy's signal handler first: it shut the context down, and creating the node's next
        # publisher failed with "context is invalid". The same clean stop.
        return _clean_stop(None)
    # Ctrl-C after the node was made, before it spins: rclpy's signal handler shut the context down, and an
    # executor cannot be made on it (its guard condition fails, and rclpy's half-made executor prints a traceback
    # when collected). The same clean stop, checked first and, for a Ctrl-C in between, caught.
    if not rclpy.ok():
        return _clean_stop(node)
    try:
        release_memory_periodically(node)
        executor = make_executor(threads)
        executor.add_node(node)
    except KeyboardInterrupt:
        return _clean_stop(node)
    except RCLError:
        if rclpy.ok():
            raise
        return _clean_stop(node)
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
    except RuntimeError:  # RCLError is one
        if rclpy.ok():
            raise
        # the context was shut down by Ctrl-C while configuring or activating (see above), or while the executor
        # took a message: rclpy then raises "Unable to convert call argument '0' to Python object" from the
        # subscription the shutdown destroyed (seen in `make demo`'s perception node). A clean stop either way.
    finally:
        executor.shutdown()
        _run_exit_hooks(node, code)
        node.destroy_node()
        rclpy.try_shutdown()
    return code
