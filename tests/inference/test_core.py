"""The plain-Python parts: dynamic batcher, episode cache, chunk labels."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from expres.services.common.exceptions import ConflictError, NotFoundError
from expres.services.inference.batcher import BatcherStopped, DynamicBatcher
from expres.services.inference.episode_cache import CachedStep, EpisodeCache
from expres.services.inference.labels import chunk_label


def test_batcher_groups_concurrent_items_and_runs_controls_between_batches():
    seen: list[list[int]] = []
    gate = threading.Event()
    running = threading.Event()

    def run(items):
        running.set()
        gate.wait(5)
        seen.append(list(items))
        return [item * 10 for item in items]

    batcher: DynamicBatcher[int, int] = DynamicBatcher(run, max_batch=3, max_wait_s=1.0)
    batcher.start()
    try:
        first = batcher.submit(0)  # runs alone and blocks on the gate while the others queue up
        assert running.wait(5)  # item 0's batch has started: the next items cannot join it
        tickets = [batcher.expect() for _ in range(4)]
        futures = [batcher.submit(i, tickets[i - 1]) for i in (1, 2, 3)]
        control = batcher.call_future(lambda: list(map(len, seen)))
        last = batcher.submit(4, tickets[3])
        gate.set()
        assert first.result(5)[0] == 0
        results = [future.result(5) for future in futures]
        assert [value for value, _ in results] == [10, 20, 30]
        assert {info.size for _, info in results} == {3}
        # The control call ran after the batch [1, 2, 3] and before item 4.
        assert control.result(5) == [1, 3]
        assert last.result(5)[1].size == 1
    finally:
        batcher.stop()
    with pytest.raises(BatcherStopped):
        batcher.submit(5)


def test_batcher_does_not_wait_when_nobody_else_is_coming():
    batcher: DynamicBatcher[int, int] = DynamicBatcher(lambda items: list(items), max_batch=8, max_wait_s=5.0)
    batcher.start()
    try:
        started = time.perf_counter()
        value, info = batcher.submit(7).result(5)
        assert value == 7 and info.size == 1 and time.perf_counter() - started < 1.0
    finally:
        batcher.stop()


def test_batcher_failure_reaches_every_request_of_the_batch():
    def run(items):
        raise ValueError("boom")

    batcher: DynamicBatcher[int, int] = DynamicBatcher(run, max_batch=4, max_wait_s=0.0)
    batcher.start()
    try:
        with pytest.raises(ValueError, match="boom"):
            batcher.submit(1).result(5)
        assert batcher.alive  # the worker survives
    finally:
        batcher.stop()


def test_batcher_workers_overlap_batches_and_control_calls_run_alone():
    both_running = threading.Barrier(2, timeout=5)
    lock = threading.Lock()
    running = [0]
    during_control: list[int] = []

    def run(items):
        with lock:
            running[0] += 1
        try:
            if items[0] < 2:
                both_running.wait()  # the first two batches only get past this if they overlap
            return list(items)
        finally:
            with lock:
                running[0] -= 1

    def control():
        for _ in range(5):  # nothing starts while a control call runs
            during_control.append(running[0])
            time.sleep(0.02)
        return "done"

    batcher: DynamicBatcher[int, int] = DynamicBatcher(run, max_batch=1, max_wait_s=0.0, workers=2)
    batcher.start()
    try:
        assert batcher.workers == 2 and batcher.alive
        first, second = batcher.submit(0), batcher.submit(1)
        control_future = batcher.call_future(control)
        later = [batcher.submit(i) for i in (2, 3, 4)]
        assert [first.result(5)[0], second.result(5)[0]] == [0, 1]
        assert control_future.result(5) == "done"
        assert during_control == [0] * 5
        assert [future.result(5)[0] for future in later] == [2, 3, 4]
    finally:
        started = time.perf_counter()
        batcher.stop()
    assert not any(thread.is_alive() for thread in batcher._threads)
    assert time.perf_counter() - started < 2.0


def test_with_several_workers_a_control_call_keeps_its_place_in_the_queue():
    order: list[str] = []
    overtaken = threading.Event()  # item 1 ran: with the control call still queued, it must not have

    def run(items):
        if items[0] == 0:
            # Holds this batch, and the control call queued behind it, for 0.5 s from its start: were
            # another worker allowed to overtake the control call, it would run item 1 meanwhile, and
            # that ends the wait at once.
            overtaken.wait(0.5)
        order.extend(str(item) for item in items)
        if items[0] == 1:
            overtaken.set()
        return list(items)

    batcher: DynamicBatcher[int, int] = DynamicBatcher(run, max_batch=2, max_wait_s=1.0, workers=2)
    # Queued before the workers start: the batch gathering item 0 meets the control call next.
    first = batcher.submit(0)
    control = batcher.call_future(lambda: order.append("control"))
    later = batcher.submit(1)
    batcher.start()
    try:
        for future in (first, control, later):
            future.result(5)
        assert order == ["0", "control", "1"]
    finally:
        batcher.stop()


def step(index: int, dim: int = 256) -> CachedStep:
    return CachedStep(index, np.zeros(dim, np.float32), "do it", None)


def test_episode_cache_lifecycle():
    cache = EpisodeCache(max_bytes=1 << 20, ttl_s=60)
    cache.add("a", step(4))
    cache.add("a", step(0))
    cache.add("a", step(4))  # a retried query replaces its step
    assert [s.step_index for s in cache.begin_outcome("a")] == [0, 4]
    with pytest.raises(ConflictError):
        cache.begin_outcome("a")  # an outcome is being written
    cache.abort_outcome("a")
    assert len(cache.begin_outcome("a")) == 2
    cache.finish_outcome("a")
    assert cache.nbytes == 0 and len(cache) == 0
    with pytest.raises(ConflictError):
        cache.begin_outcome("a")
    with pytest.raises(ConflictError):
        cache.add("a", step(8))
    with pytest.raises(NotFoundError):
        cache.begin_outcome("b")


def test_episode_cache_ttl_and_memory_bound():
    now = [0.0]
    one = step(0).nbytes
    cache = EpisodeCache(max_bytes=3 * one, ttl_s=10, clock=lambda: now[0])
    cache.add("old", step(0))
    now[0] = 5
    cache.add("mid", step(0))
    cache.add("mid", step(1))
    cache.add("old", step(1))  # "old" is now the most recently used; the budget (3 steps) is exceeded
    assert len(cache) == 1 and cache.nbytes == 2 * one
    with pytest.raises(NotFoundError):
        cache.begin_outcome("mid")
    now[0] = 16  # "old" last seen at 5: idle 11 s > 10 s
    assert cache.sweep() == 1 and cache.nbytes == 0


def test_a_kept_frame_counts_against_the_cache_bound():
    framed = CachedStep(0, np.zeros(256, np.float32), "do it", None, np.zeros((80, 80, 3), np.uint8))
    assert framed.nbytes == step(0).nbytes + 80 * 80 * 3
    cache = EpisodeCache(max_bytes=2 * framed.nbytes, ttl_s=10)
    cache.add("a", framed)
    cache.add("b", framed)
    cache.add("c", framed)  # over the bound: the least recently used episode goes
    assert len(cache) == 2 and cache.nbytes == 2 * framed.nbytes
    assert [s.frame is not None for s in cache.begin_outcome("c")] == [True]


def test_chunk_label_pads_with_the_last_action():
    rows = np.arange(5 * 7, dtype=np.float32).reshape(5, 7)
    np.testing.assert_array_equal(chunk_label(rows, 1, 3), rows[1:4])
    np.testing.assert_array_equal(chunk_label(rows, 3, 4), rows[[3, 4, 4, 4]])
    with pytest.raises(ValueError):
        chunk_label(rows, 5, 2)
