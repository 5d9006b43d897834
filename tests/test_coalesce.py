"""t3dp_nodes.coalesce.LatestWorker: the newest-wins hand-off perception and the policy do their work in."""

from __future__ import annotations

import threading

from t3dp_nodes.coalesce import LatestWorker


def test_items_offered_while_busy_collapse_to_the_newest():
    started, release = threading.Event(), threading.Event()
    seen: list[int] = []

    def process(item: int) -> None:
        seen.append(item)
        if item == 0:
            started.set()
            release.wait(5.0)

    worker = LatestWorker(process, name="test-worker")
    try:
        worker.offer(0)
        assert started.wait(5.0)
        for k in range(1, 6):  # all arrive while item 0 is processed: only the newest survives
            worker.offer(k)
        release.set()
        assert worker.idle(5.0)
        assert seen == [0, 5]
        assert worker.replaced == 4 and worker.processed == 2
    finally:
        worker.stop()
    assert not worker.alive


def test_stop_lets_the_running_item_finish_and_drops_the_waiting_one():
    started, release = threading.Event(), threading.Event()
    done: list[int] = []

    def process(item: int) -> None:
        started.set()
        release.wait(5.0)
        done.append(item)

    worker = LatestWorker(process, name="test-worker")
    worker.offer(1)
    assert started.wait(5.0)
    worker.offer(2)
    threading.Timer(0.2, release.set).start()
    worker.stop()  # returns only after item 1 finished
    assert done == [1] and not worker.alive
    worker.offer(3)  # ignored after stop
    assert done == [1]


def test_an_exception_reaches_on_error_and_the_worker_keeps_going():
    errors: list[BaseException] = []
    seen: list[int] = []

    def process(item: int) -> None:
        if item == 1:
            raise ValueError("bad item")
        seen.append(item)

    worker = LatestWorker(process, name="test-worker", on_error=errors.append)
    try:
        worker.offer(1)
        assert worker.idle(5.0)
        worker.offer(2)
        assert worker.idle(5.0)
    finally:
        worker.stop()
    assert [str(e) for e in errors] == ["bad item"] and seen == [2]
