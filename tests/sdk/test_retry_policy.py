"""The pure retry policy: which attempts are retried, how long to wait, how Retry-After is read."""

from __future__ import annotations

import random
from datetime import datetime, timedelta, timezone
from email.utils import format_datetime

import pytest

from expres.clients.sdk.retry import (
    RETRYABLE_STATUSES,
    RetryPolicy,
    backoff_delay,
    parse_retry_after,
    retry_delay,
)

POLICY = RetryPolicy(max_retries=3, backoff_s=0.5, max_backoff_s=2.0, max_retry_after_s=10.0)


def test_retry_after_reads_seconds_and_http_dates() -> None:
    now = datetime(2025, 1, 1, 12, 0, 0, tzinfo=timezone.utc)
    assert parse_retry_after("7") == 7.0
    assert parse_retry_after(" 1.5 ") == 1.5
    assert parse_retry_after(format_datetime(now + timedelta(seconds=30), usegmt=True), now=now) == 30.0
    assert parse_retry_after(format_datetime(now - timedelta(seconds=30), usegmt=True), now=now) == 0.0
    assert parse_retry_after("-4") == 0.0


@pytest.mark.parametrize("value", [None, "", "soon", "Mon, 99 Foo"])
def test_unreadable_retry_after_is_ignored(value: str | None) -> None:
    assert parse_retry_after(value) is None


def test_backoff_grows_exponentially_with_full_jitter_up_to_the_cap() -> None:
    rng = random.Random(0)
    for retry, ceiling in enumerate([0.5, 1.0, 2.0, 2.0, 2.0]):
        draws = [backoff_delay(POLICY, retry, rng) for _ in range(400)]
        assert min(draws) >= 0.0 and max(draws) <= ceiling
        # Full jitter: spread over the whole interval, not bunched at the ceiling.
        assert min(draws) < 0.1 * ceiling and max(draws) > 0.9 * ceiling


def test_non_idempotent_calls_are_never_retried() -> None:
    for status in [None, *RETRYABLE_STATUSES]:
        assert retry_delay(POLICY, idempotent=False, retry=0, status_code=status) is None


@pytest.mark.parametrize("status", [None, 429, 502, 503, 504])
def test_idempotent_calls_retry_transport_failures_and_not_now_statuses(status: int | None) -> None:
    delay = retry_delay(POLICY, idempotent=True, retry=0, status_code=status, rng=random.Random(1))
    assert delay is not None and 0.0 <= delay <= 0.5


@pytest.mark.parametrize("status", [400, 401, 404, 409, 413, 422, 500])
def test_answers_that_a_retry_cannot_change_are_not_retried(status: int) -> None:
    assert retry_delay(POLICY, idempotent=True, retry=0, status_code=status) is None


def test_retries_stop_after_max_retries() -> None:
    assert retry_delay(POLICY, idempotent=True, retry=2, status_code=503) is not None
    assert retry_delay(POLICY, idempotent=True, retry=3, status_code=503) is None
    assert retry_delay(RetryPolicy(max_retries=0), idempotent=True, retry=0, status_code=None) is None


def test_retry_after_sets_a_floor_and_a_too_long_one_gives_up() -> None:
    assert retry_delay(POLICY, idempotent=True, retry=0, status_code=503, retry_after_s=4.0) == 4.0
    assert retry_delay(POLICY, idempotent=True, retry=0, status_code=503, retry_after_s=11.0) is None


def test_policy_refuses_negative_values() -> None:
    with pytest.raises(ValueError, match="max_retries"):
        RetryPolicy(max_retries=-1)
    with pytest.raises(ValueError):
        RetryPolicy(backoff_s=-0.1)
