"""Frame embeddings of running episodes, kept so an outcome report needs no pixels (and, where the
service keeps frames for the memory, each query's frame as the encoder took it).

Bounded two ways: an episode idle for longer than the time-to-live is dropped, and when the total
exceeds the byte budget the least recently used episodes go first. Finished episodes are remembered
(ids only, bounded) so that a second outcome for the same episode is told apart from an unknown one.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from expres.services.common.exceptions import ConflictError, NotFoundError

# Rough fixed cost of one step besides its arrays (dict slot, dataclass, instruction reference).
_STEP_OVERHEAD_BYTES = 200


@dataclass(frozen=True)
class CachedStep:
    step_index: int
    embedding: np.ndarray  # float32 (D,), unit norm
    instruction: str
    state: np.ndarray | None
    frame: np.ndarray | None = None  # uint8 (S, S, 3), the encoder's input

    @property
    def nbytes(self) -> int:
        state_bytes = 0 if self.state is None else self.state.nbytes
        frame_bytes = 0 if self.frame is None else self.frame.nbytes
        return (
            self.embedding.nbytes + state_bytes + frame_bytes + len(self.instruction) + _STEP_OVERHEAD_BYTES
        )


@dataclass
class Episode:
    episode_id: str
    steps: dict[int, CachedStep] = field(default_factory=dict)
    last_seen: float = 0.0
    nbytes: int = 0
    owner: str | None = None  # the site of the site-bound key that started it; None: any caller's


def episode_in_use(episode_id: str) -> ConflictError:
    """A site-bound robot naming an episode another robot started (its steps would mix into it)."""
    return ConflictError(f"episode id {episode_id!r} is in use by another robot; use one of your own")


class EpisodeCache:
    def __init__(
        self,
        max_bytes: int,
        ttl_s: float,
        finished_memory: int = 100_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_bytes = max_bytes
        self.ttl_s = ttl_s
        self._finished_memory = finished_memory
        self._clock = clock
        self._episodes: OrderedDict[str, Episode] = OrderedDict()  # least recently used first
        self._finished: OrderedDict[str, None] = OrderedDict()
        self._in_progress: set[str] = set()  # outcomes being written right now
        self._nbytes = 0
        self._lock = threading.Lock()

    @property
    def nbytes(self) -> int:
        return self._nbytes

    def __len__(self) -> int:
        return len(self._episodes)

    def add(self, episode_id: str, step: CachedStep, owner: str | None = None) -> None:
        """Keep a step's embedding; a repeated step index replaces the earlier one (a retried query).
        `owner`: the site of a site-bound caller; an episode started by one owner takes no step of
        another (409), so robots of two sites cannot write into one episode."""
        with self._lock:
            if episode_id in self._finished:
                raise ConflictError(
                    f"episode {episode_id!r} already reported its outcome; use a new episode id"
                )
            now = self._clock()
            self._expire(now)
            current = self._episodes.get(episode_id)
            if current is not None and current.owner != owner:
                raise episode_in_use(episode_id)
            episode = self._episodes.pop(episode_id, None) or Episode(episode_id, owner=owner)
            previous = episode.steps.get(step.step_index)
            if previous is not None:
                episode.nbytes -= previous.nbytes
                self._nbytes -= previous.nbytes
            episode.steps[step.step_index] = step
            episode.nbytes += step.nbytes
            self._nbytes += step.nbytes
            episode.last_seen = now
            self._episodes[episode_id] = episode
            self._enforce_budget(keep=episode_id)

    def check_open(self, episode_id: str) -> None:
        """409 when the episode already reported its outcome (its id must not be reused)."""
        with self._lock:
            if episode_id in self._finished or episode_id in self._in_progress:
                raise ConflictError(
                    f"episode {episode_id!r} already reported its outcome; use a new episode id"
                )

    def owned_elsewhere(self, episode_id: str, owner: str) -> bool:
        """Whether a running episode of this id was started by another owner (or by an unbound caller)."""
        with self._lock:
            episode = self._episodes.get(episode_id)
            return episode is not None and episode.owner != owner

    def begin_outcome(self, episode_id: str, owner: str | None = None) -> list[CachedStep]:
        """The episode's steps in order, reserved for one outcome writer (409 for a second one).
        With `owner` (a site-bound caller's site), an episode another owner started is as unknown (404,
        the same answer: nothing says it exists)."""
        with self._lock:
            self._expire(self._clock())
            if episode_id in self._finished or episode_id in self._in_progress:
                raise ConflictError(f"episode {episode_id!r} already reported its outcome")
            episode = self._episodes.get(episode_id)
            if episode is None or (owner is not None and episode.owner != owner):
                raise NotFoundError(
                    f"unknown episode {episode_id!r}: no /v1/act call named it, or it expired "
                    f"(idle for more than {self.ttl_s:g} s, or evicted by the cache's memory bound)"
                )
            self._in_progress.add(episode_id)
            return [episode.steps[index] for index in sorted(episode.steps)]

    def finish_outcome(self, episode_id: str) -> None:
        """The outcome is stored: forget the frames, remember the id."""
        with self._lock:
            self._in_progress.discard(episode_id)
            episode = self._episodes.pop(episode_id, None)
            if episode is not None:
                self._nbytes -= episode.nbytes
            self._finished[episode_id] = None
            while len(self._finished) > self._finished_memory:
                self._finished.popitem(last=False)

    def abort_outcome(self, episode_id: str) -> None:
        """Storing failed: the episode stays, so the robot can retry the same report."""
        with self._lock:
            self._in_progress.discard(episode_id)
            episode = self._episodes.get(episode_id)
            if episode is not None:
                episode.last_seen = self._clock()

    def sweep(self) -> int:
        with self._lock:
            return self._expire(self._clock())

    def _expire(self, now: float) -> int:
        expired = [
            episode_id
            for episode_id, episode in self._episodes.items()
            if now - episode.last_seen > self.ttl_s and episode_id not in self._in_progress
        ]
        for episode_id in expired:
            self._drop(episode_id)
        return len(expired)

    def _enforce_budget(self, keep: str) -> None:
        for episode_id in list(self._episodes):
            if self._nbytes <= self.max_bytes:
                return
            if episode_id != keep and episode_id not in self._in_progress:
                self._drop(episode_id)

    def _drop(self, episode_id: str) -> None:
        episode = self._episodes.pop(episode_id)
        self._nbytes -= episode.nbytes
