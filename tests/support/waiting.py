"""Polling until a condition holds, for tests of background work (a worker, a replica, a service)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_for(
    condition: Callable[[], T], timeout: float = 10.0, poll: float = 0.05, what: str = "condition"
) -> T:
    """The first truthy value of `condition()`, called every `poll` seconds; an AssertionError naming
    `what` once `timeout` seconds (a monotonic deadline) have passed without one."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        assert time.monotonic() < deadline, f"{what} not met in {timeout:g} s"
        time.sleep(poll)
