"""Newest-wins work off the executor thread (ROS-free): perception's clouds, the policy's chunks.

    worker = LatestWorker(process_cloud, name="t3dp-perception")   # on_activate
    worker.offer(msg)            # subscription callback: returns at once; a waiting item is replaced
    worker.stop()                # on_deactivate / on_cleanup: waits for a running process() call

Why a thread and not a callback group under a MultiThreadedExecutor: rclpy's MultiThreadedExecutor in Jazzy
(7.1.x) re-yields tasks still queued in its thread pool and returns from its wait at once while any is
queued (ros2/rclpy#1452, fixed upstream by ros2/rclpy#1547 after Jazzy's release), so under 30 Hz 6 MB clouds
its threads spin and take the CPU and the GIL from the callbacks. Measured with py-spy in the perception
process on this 2-core machine, bag replayed at 30 Hz: ~60 % of the samples in the executor's loop and 36 of
180 clouds processed (2 executor threads) vs 164 of 180 and ~1/4 of the CPU with a SingleThreadedExecutor.
So every node runs under a SingleThreadedExecutor and the long work (5 ms preprocessing, 20-60 ms DDIM chunk)
runs here, one item at a time, so that the executor keeps taking joint states and observations meanwhile.
"""

from __future__ import annotations

import threading
from typing import Callable, Generic, TypeVar

__all__ = ["LatestWorker"]

T = TypeVar("T")


class LatestWorker(Generic[T]):
    """A thread that runs ``process(item)`` for the newest offered item, one at a time.

    Args:
        process: the work; runs in the worker thread.
        name: thread name (shows in py-spy / gdb).
        on_error: called with an exception ``process`` let escape (the worker keeps running); default: none
            (the exception is dropped, so ``process`` should report its own errors).

    ``replaced`` counts items overwritten before the worker took them (the newest won); ``processed`` counts
    ``process`` calls that returned or raised.
    """

    def __init__(self, process: Callable[[T], None], *, name: str,
                 on_error: Callable[[BaseException], None] | None = None) -> None:
        self._process = process
        self._on_error = on_error
        self._cond = threading.Condition()
        self._item: T | None = None
        self._has_item = False
        self._stopping = False
        self._busy = False
        self.replaced = 0
        self.processed = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` was called: a running ``process`` should publish nothing more."""
        return self._stopping

    def offer(self, item: T) -> None:
        """Hand ``item`` to the worker (replacing one it has not taken yet); never blocks on the work."""
        with self._cond:
            if self._stopping:
                return
            if self._has_item:
                self.replaced += 1
            self._item, self._has_item = item, True
            self._cond.notify()

    def idle(self, timeout_s: float | None = None) -> bool:
        """Wait until nothing is waiting or running (or the worker ended); False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._stopping or (not self._has_item and not self._busy), timeout_s)

    def stop(self, timeout_s: float | None = None) -> bool:
        """Drop a waiting item, let a running ``process`` finish and end the thread (idempotent).

        Returns False when the thread is still running after ``timeout_s`` (default: wait as long as it takes;
        a node's work item takes milliseconds to a second).
        """
        with self._cond:
            self._stopping = True
            self._item, self._has_item = None, False
            self._cond.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._has_item or self._stopping)
                if self._stopping:
                    self._cond.notify_all()
                    return
                item, self._item, self._has_item = self._item, None, False
                self._busy = True
            try:
                self._process(item)  # type: ignore[arg-type]
            except Exception as exc:  # noqa: BLE001 - one bad item must not end the worker
                if self._on_error is not None:
                    try:
                        self._on_error(exc)
                    except Exception:  # noqa: BLE001, S110 - reporting failed (e.g. during teardown): go on
                        pass
            finally:
                with self._cond:
                    self._busy = False
                    self.processed += 1
                    self._cond.notify_all()
