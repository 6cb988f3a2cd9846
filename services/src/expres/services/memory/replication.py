"""The change feed that keeps PostgreSQL replicas' indexes current.

Every write transaction records the experience ids it touched in `experience_changes` and NOTIFYs
(`log_changes`); each replica reads the feed in seq order from the last seq it applied (`read_changes`,
`live_rows`; `ExperienceStore.catch_up` applies them to its indexes). `ChangeFeed` is the thread that
LISTENs: a notification only says "something changed", so one lost while the connection was down is
never a lost experience: the feed also catches up every `poll_s` seconds, and after every reconnection.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from sqlalchemy import Connection, insert, make_url, select, text

from expres.services.memory.db import ID_CHUNK, SUMMARY_COLUMNS, experience_changes, experiences

if TYPE_CHECKING:
    from expres.services.memory.store import ExperienceStore

_log = logging.getLogger("expres.memory.replication")

CHANGES_CHANNEL = "expres_experience_changes"


@dataclass(frozen=True)
class Change:
    seq: int
    experience_id: int


def log_changes(connection: Connection, ids: Sequence[int]) -> None:
    """Records touched ids in the change feed and wakes the other replicas (on commit)."""
    if not ids:
        return
    now = time.time()
    connection.execute(
        insert(experience_changes), [{"experience_id": int(i), "created_at": now} for i in ids]
    )
    notify_replicas(connection)


def notify_replicas(connection: Connection) -> None:
    """Wakes every replica's feed when the transaction commits (they then read what changed)."""
    connection.execute(text("SELECT pg_notify(:channel, '')"), {"channel": CHANGES_CHANNEL})


def read_changes(connection: Connection, after_seq: int) -> list[Change]:
    """The feed's entries after `after_seq`, in seq order."""
    rows = connection.execute(
        select(experience_changes.c.seq, experience_changes.c.experience_id)
        .where(experience_changes.c.seq > after_seq)
        .order_by(experience_changes.c.seq)
    )
    return [Change(int(row.seq), int(row.experience_id)) for row in rows]


def live_rows(connection: Connection, ids: Sequence[int]) -> list[Any]:
    """The index rows (`SUMMARY_COLUMNS` and the buffer) of those ids that are stored and not archived."""
    live: list[Any] = []
    for start in range(0, len(ids), ID_CHUNK):
        live.extend(
            connection.execute(
                select(*SUMMARY_COLUMNS, experiences.c.success).where(
                    experiences.c.id.in_(ids[start : start + ID_CHUNK]), experiences.c.archived.is_(False)
                )
            )
        )
    return live


def _libpq_url(url: str) -> str:
    """The SQLAlchemy URL as psycopg takes it (no `+psycopg` driver suffix)."""
    return make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)


class ChangeFeed:
    """A daemon thread per replica; `stop()` ends it within about `poll_s`."""

    def __init__(self, store: ExperienceStore, poll_s: float = 1.0) -> None:
        self.store = store
        self.poll_s = poll_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="memory-change-feed", daemon=True)

    def start(self) -> ChangeFeed:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10 * self.poll_s + 5)

    def _run(self) -> None:
        import psycopg  # the postgres extra; a SQLite install never starts a feed

        while not self._stop.is_set():
            try:
                self._listen()
            except (psycopg.Error, OSError) as error:  # the database went away: retry, then catch up
                _log.warning("change feed: %s; reconnecting", error)
                self._stop.wait(self.poll_s)

    def _listen(self) -> None:
        import psycopg

        with psycopg.connect(_libpq_url(self.store.url), autocommit=True) as connection:
            connection.execute(f"LISTEN {CHANGES_CHANNEL}")
            self._catch_up()  # whatever was committed before LISTEN took effect
            while not self._stop.is_set():
                # A wake-up or the poll's timeout: either way, catch up (the poll is the safety net).
                for _ in connection.notifies(timeout=self.poll_s, stop_after=1):
                    pass
                self._catch_up()

    def _catch_up(self) -> None:
        try:
            self.store.catch_up()
        except Exception as error:  # a failed catch-up is retried at the next wake-up or poll
            _log.warning("change feed: catch-up failed: %s", error)
