"""Retry policy as pure functions, shared by the sync and the async clients.

Only idempotent calls are retried (GET, PUT, DELETE and the POSTs that only read, like retrieve and
batches): a retried insert, outcome or job creation could be stored twice when the first answer was
lost on the way back. Retried are transport failures and timeouts, and the statuses that mean "not
now" (429, 502, 503, 504). The wait is exponential backoff with full jitter, and at least what the
server's `Retry-After` asks for.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from datetime import datetime, timezone
from email.utils import parsedate_to_datetime

RETRYABLE_STATUSES = frozenset({429, 502, 503, 504})


@dataclass(frozen=True)
class RetryPolicy:
    """`max_retries` extra attempts after the first; waits grow as `backoff_s * 2**retry`, each drawn
    uniformly in [0, that] (full jitter), capped at `max_backoff_s`. A `Retry-After` longer than
    `max_retry_after_s` is not waited for: the error is raised with its `retry_after_s` instead."""

    max_retries: int = 3
    backoff_s: float = 0.25
    max_backoff_s: float = 8.0
    max_retry_after_s: float = 30.0

    def __post_init__(self) -> None:
        if self.max_retries < 0:
            raise ValueError(f"max_retries is {self.max_retries}; expected >= 0")
        if self.backoff_s < 0 or self.max_backoff_s < 0 or self.max_retry_after_s < 0:
            raise ValueError("backoff_s, max_backoff_s and max_retry_after_s must be >= 0")


def parse_retry_after(value: str | None, now: datetime | None = None) -> float | None:
    """Seconds to wait from a `Retry-After` header: delta-seconds or an HTTP date; None if absent or
    unreadable (a malformed header must not turn a retryable answer into a crash)."""
    if value is None:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return max(0.0, (when - (now or datetime.now(timezone.utc))).total_seconds())


def backoff_delay(policy: RetryPolicy, retry: int, rng: random.Random | None = None) -> float:
    """Wait before retry number `retry` (0-based): full jitter over the exponential ceiling."""
    ceiling = min(policy.max_backoff_s, policy.backoff_s * (2**retry))
    return (rng or random).uniform(0.0, ceiling)


def retry_delay(
    policy: RetryPolicy,
    *,
    idempotent: bool,
    retry: int,
    status_code: int | None,
    retry_after_s: float | None = None,
    rng: random.Random | None = None,
) -> float | None:
    """How long to wait before retry number `retry` (0-based), or None to give up.

    `status_code` is None when the attempt got no answer (transport error or timeout), which is
    retryable; an answer is retryable only with a status in RETRYABLE_STATUSES."""
    if not idempotent or retry >= policy.max_retries:
        return None
    if status_code is not None and status_code not in RETRYABLE_STATUSES:
        return None
    delay = backoff_delay(policy, retry, rng)
    if retry_after_s is not None:
        if retry_after_s > policy.max_retry_after_s:
            return None
        delay = max(delay, retry_after_s)
    return delay
