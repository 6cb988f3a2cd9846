"""Keeps a PostgreSQL replica's indexes current: LISTEN for the writers' NOTIFY, then catch up by seq.

A notification only says "something changed"; what changed is read from `experience_changes` in seq
order (ExperienceStore.catch_up), so a notification lost while the connection was down is never a lost
experience: the feed also catches up every `poll_s` seconds, and after every reconnection.
"""

from __future__ import annotations

import logging
import threading

import psycopg
from sqlalchemy import make_url

from expres.services.memory.store import CHANGES_CHANNEL, ExperienceStore

_log = logging.getLogger("expres.memory.replication")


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
        while not self._stop.is_set():
            try:
                self._listen()
            except (psycopg.Error, OSError) as error:  # the database went away: retry, then catch up
                _log.warning("change feed: %s; reconnecting", error)
                self._stop.wait(self.poll_s)

    def _listen(self) -> None:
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
