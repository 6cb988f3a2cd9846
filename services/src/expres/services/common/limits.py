"""Per-key token buckets: a robot that floods outcomes or act queries is answered 429 with
`Retry-After`, so it cannot starve the others.

Each route says which budget it draws on (`@admits(..., limit="act")` or `"write"`); each role has a rate
(requests per second) and a burst per budget, from `EXPRES_RATE_LIMITS`. The buckets live in the
process: with several replicas behind a balancer a key gets each replica's budget. A call relayed by a
service (the inference service writing a robot's outcome to the memory) was counted where the robot
called, and is not counted again.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal

Budget = Literal["act", "write"]
BUDGETS: tuple[Budget, ...] = ("act", "write")


@dataclass(frozen=True)
class Rate:
    per_s: float
    burst: float

    def __post_init__(self) -> None:
        if not self.per_s > 0 or not self.burst >= 1:
            raise ValueError(f"a rate needs per_s > 0 and burst >= 1, got {self.per_s}, {self.burst}")


def parse_limits(spec: Mapping[str, str]) -> dict[tuple[str, Budget], Rate]:
    """{"robot.act": "50/s burst 100", ...} -> rates; `RATE[/s][ burst B]`, burst defaulting to 2 s of
    rate (at least 1)."""
    rates: dict[tuple[str, Budget], Rate] = {}
    for name, text in spec.items():
        role, _, budget = name.partition(".")
        if budget not in BUDGETS or not role:
            raise ValueError(f"rate limit {name!r}: expected ROLE.act or ROLE.write")
        words = text.replace("/s", "").split()
        try:
            per_s = float(words[0])
            burst = float(words[2]) if len(words) == 3 and words[1] == "burst" else max(1.0, 2 * per_s)
            if len(words) not in (1, 3):
                raise ValueError
        except (ValueError, IndexError):
            raise ValueError(
                f"rate limit {name!r}: expected 'RATE/s' or 'RATE/s burst N', got {text!r}"
            ) from None
        try:
            rates[(role, budget)] = Rate(per_s, burst)
        except ValueError as exc:
            raise ValueError(f"rate limit {name!r}: {exc}") from None
    return rates


class RateLimiter:
    def __init__(
        self, rates: Mapping[tuple[str, Budget], Rate], clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.rates = dict(rates)
        self.clock = clock
        self._buckets: dict[tuple[str, Budget], tuple[float, float]] = {}  # (tokens, at)
        self._lock = threading.Lock()
        self.refused: dict[Budget, int] = {budget: 0 for budget in BUDGETS}

    def take(self, name: str, role: str, budget: Budget) -> float | None:
        """None: allowed (one token taken); else the seconds until the key may try again."""
        rate = self.rates.get((role, budget))
        if rate is None:
            return None
        now = self.clock()
        with self._lock:
            tokens, at = self._buckets.get((name, budget), (rate.burst, now))
            tokens = min(rate.burst, tokens + (now - at) * rate.per_s)
            if tokens >= 1:
                self._buckets[(name, budget)] = (tokens - 1, now)
                return None
            self._buckets[(name, budget)] = (tokens, now)
            self.refused[budget] += 1
            return (1 - tokens) / rate.per_s


def retry_after_header(seconds: float) -> str:
    return str(max(1, math.ceil(seconds)))
