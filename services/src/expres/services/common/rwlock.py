"""A readers-writer lock: readers share a resource, a writer takes it alone.

numpy, FAISS and torch release the GIL while they compute, so readers really run in parallel: searches
of the memory index, forward passes of the serving policy. A mutation (an insert into the index, an
adapter swap) must not happen under them. Writers are preferred, so a stream of readers cannot starve
one. Not re-entrant: a reader that asks again while a writer waits would wait forever.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager


class ReadWriteLock:
    def __init__(self) -> None:
        self._condition = threading.Condition(threading.Lock())
        self._readers = 0
        self._writer = False
        self._writers_waiting = 0

    @property
    def writer_active_or_waiting(self) -> bool:
        """Read without the lock: a hint for a caller that must not wait (the event loop), not a promise."""
        return self._writer or self._writers_waiting > 0

    @contextmanager
    def reading(self) -> Iterator[None]:
        with self._condition:
            while self._writer or self._writers_waiting:
                self._condition.wait()
            self._readers += 1
        try:
            yield
        finally:
            with self._condition:
                self._readers -= 1
                if self._readers == 0:
                    self._condition.notify_all()

    @contextmanager
    def writing(self) -> Iterator[None]:
        with self._condition:
            self._writers_waiting += 1
            while self._writer or self._readers:
                self._condition.wait()
            self._writers_waiting -= 1
            self._writer = True
        try:
            yield
        finally:
            with self._condition:
                self._writer = False
                self._condition.notify_all()
