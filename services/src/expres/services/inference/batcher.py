"""Dynamic batching: concurrent requests share one forward pass, run on worker threads off the loop.

A batch closes when it holds `max_batch` items, or `max_wait_s` after its first item arrived, or as soon
as no other request is on its way: callers announce themselves (`expect()`) before they decode their
input, so a lone client never waits for company that is not coming, while eight concurrent clients
fill a batch.

With several workers, one gathers the next batch while the others run theirs: torch releases the GIL
while it computes, so on two cores two batches overlap (and the event loop's work between them no
longer idles the model). Batches share the model under a readers-writer lock; control calls
(`call(fn)`) take it alone, between batches. This is how the serving adapter is swapped atomically:
every batch runs wholly on one adapter.
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from expres.services.common.rwlock import ReadWriteLock

ItemT = TypeVar("ItemT")
ResultT = TypeVar("ResultT")
ReturnT = TypeVar("ReturnT")


@dataclass(frozen=True)
class BatchInfo:
    size: int
    queue_s: float  # this item's wait from submission to the batch starting
    run_s: float  # the batch's run time


class Ticket:
    """An announced request: counted as "on its way" until it is submitted or withdrawn."""

    def __init__(self, batcher: DynamicBatcher[Any, Any]) -> None:
        self._batcher = batcher
        self._open = True

    def close(self) -> None:
        if self._open:
            self._open = False
            self._batcher._arrived()

    def __enter__(self) -> Ticket:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


@dataclass
class _Entry(Generic[ItemT, ResultT]):
    item: ItemT
    future: Future[tuple[ResultT, BatchInfo]]
    submitted: float = field(default_factory=time.perf_counter)


@dataclass
class _Control:
    function: Callable[[], Any]
    future: Future[Any]


_STOP = object()


class BatcherStopped(RuntimeError):
    """The batcher was stopped; nothing more runs."""


class DynamicBatcher(Generic[ItemT, ResultT]):
    def __init__(
        self,
        run_batch: Callable[[Sequence[ItemT]], Sequence[ResultT]],
        max_batch: int,
        max_wait_s: float,
        name: str = "batcher",
        workers: int = 1,
    ) -> None:
        if max_batch < 1 or max_wait_s < 0 or workers < 1:
            raise ValueError("max_batch and workers must be >= 1 and max_wait_s >= 0")
        self._run_batch = run_batch
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self._queue: queue.Queue[Any] = queue.Queue()
        self._expected = 0  # announced requests not yet submitted
        self._lock = threading.Lock()
        self._gathering = threading.Lock()  # one worker at a time takes items off the queue
        self._model = ReadWriteLock()  # batches share it, control calls take it alone
        self._threads = [
            threading.Thread(target=self._loop, name=name if workers == 1 else f"{name}-{i}", daemon=True)
            for i in range(workers)
        ]
        self._stopped = False
        self.batches_run = 0
        self.items_run = 0

    # --- lifecycle -------------------------------------------------------------------------------------
    @property
    def workers(self) -> int:
        return len(self._threads)

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Finish what is queued, then end the worker threads."""
        if not self._stopped:
            self._stopped = True
            self._queue.put(_STOP)  # each worker that meets it passes it on
            deadline = time.monotonic() + timeout_s
            for thread in self._threads:
                thread.join(max(0.0, deadline - time.monotonic()))

    @property
    def alive(self) -> bool:
        return all(thread.is_alive() for thread in self._threads)

    # --- submitting ------------------------------------------------------------------------------------
    def expect(self) -> Ticket:
        with self._lock:
            self._expected += 1
        return Ticket(self)

    def _arrived(self) -> None:
        with self._lock:
            self._expected -= 1

    def submit(self, item: ItemT, ticket: Ticket | None = None) -> Future[tuple[ResultT, BatchInfo]]:
        if self._stopped:
            raise BatcherStopped("the batcher is stopped")
        future: Future[tuple[ResultT, BatchInfo]] = Future()
        self._queue.put(_Entry(item, future))
        if ticket is not None:
            ticket.close()
        return future

    async def infer(self, item: ItemT, ticket: Ticket | None = None) -> tuple[ResultT, BatchInfo]:
        return await asyncio.wrap_future(self.submit(item, ticket))

    async def call(self, function: Callable[[], ReturnT]) -> ReturnT:
        """Run `function` on the worker thread between two batches; returns its result."""
        return await asyncio.wrap_future(self.call_future(function))

    def call_future(self, function: Callable[[], ReturnT]) -> Future[ReturnT]:
        if self._stopped:
            raise BatcherStopped("the batcher is stopped")
        future: Future[ReturnT] = Future()
        self._queue.put(_Control(function, future))
        return future

    # --- the worker threads ----------------------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            with self._gathering:
                first = self._queue.get()
                batch = [first] if isinstance(first, _Entry) else []
                after = self._fill(batch) if batch else first  # a control or stop met on the way
                if after is not None:
                    # Still gathering, so nothing queued after the control or stop starts before it.
                    if batch:
                        self._run(batch)
                    if after is _STOP:
                        self._drain()
                        self._queue.put(_STOP)  # the next worker stops too
                        return
                    with self._model.writing():
                        _run_control(after)
                    continue
            self._run(batch)

    def _fill(self, batch: list[_Entry[ItemT, ResultT]]) -> Any:
        """Add entries until the batch is full, the wait is over or nobody else is coming; returns a
        control item or stop marker met on the way (it runs after this batch)."""
        deadline = batch[0].submitted + self.max_wait_s
        while len(batch) < self.max_batch:
            try:
                entry = self._queue.get_nowait()
            except queue.Empty:
                remaining = deadline - time.perf_counter()
                with self._lock:
                    coming = self._expected > 0
                if remaining <= 0 or not coming:
                    return None
                try:
                    entry = self._queue.get(timeout=min(remaining, 0.0005))
                except queue.Empty:
                    continue
            if not isinstance(entry, _Entry):
                return entry
            batch.append(entry)
        return None

    def _run(self, batch: list[_Entry[ItemT, ResultT]]) -> None:
        try:
            with self._model.reading():
                started = time.perf_counter()
                results = self._run_batch([entry.item for entry in batch])
                finished = time.perf_counter()
            if len(results) != len(batch):
                raise RuntimeError(f"run_batch returned {len(results)} results for {len(batch)} items")
        except BaseException as exc:  # every waiting request learns of the failure
            for entry in batch:
                entry.future.set_exception(exc)
            return
        with self._lock:
            self.batches_run += 1
            self.items_run += len(batch)
        for entry, result in zip(batch, results, strict=True):
            entry.future.set_result(
                (result, BatchInfo(len(batch), started - entry.submitted, finished - started))
            )

    def _drain(self) -> None:
        while True:
            try:
                entry = self._queue.get_nowait()
            except queue.Empty:
                return
            if isinstance(entry, _Entry | _Control):
                entry.future.set_exception(BatcherStopped("the batcher stopped before this request ran"))


def _run_control(control: _Control) -> None:
    try:
        control.future.set_result(control.function())
    except BaseException as exc:
        control.future.set_exception(exc)
