"""The automatic adaptation trigger (paper 4.5): adapt when the success rate over the last N_w outcomes
falls below theta_adapt, there is data the current policy has not been adapted on, and no adaptation
is already queued or running.

The window must be full: the paper's point is to adapt on consistent degradation, not on one failure.
Queuing a job empties the window, so each decision rests on N_w outcomes observed after the previous
one; so does activating a new adapter, whose own performance is what counts from then on.

With a `path`, the window, the count of new experiences and the pending job are written after every
change and read back at start-up: a restart (or crash) of the inference service neither forgets the
outcomes it acknowledged nor queues a second job while one is pending.
"""

from __future__ import annotations

import threading
from collections import deque
from pathlib import Path

from expres.schemas.inference import TriggerState
from expres.services.common.state_file import read_state, write_state


class AdaptationTrigger:
    def __init__(
        self, window: int = 10, threshold: float = 0.8, enabled: bool = True, path: Path | None = None
    ) -> None:
        if window < 1 or not 0.0 <= threshold <= 1.0:
            raise ValueError("window must be >= 1 and threshold in [0, 1]")
        self.window = window
        self.threshold = threshold
        self.enabled = enabled
        self._outcomes: deque[bool] = deque(maxlen=window)
        self._new_experiences = 0
        self.pending_job_id: str | None = None
        self.last_job_id: str | None = None
        self._lock = threading.Lock()
        self.path = path
        if path is not None:
            self._restore(path)

    def _restore(self, path: Path) -> None:
        state = read_state(path)
        if state is None:
            return
        # The newest outcomes are kept when the window was made smaller since the state was written.
        self._outcomes.extend(bool(outcome) for outcome in state.get("outcomes", []))
        self._new_experiences = int(state.get("new_experiences", 0))
        self.pending_job_id = state.get("pending_job_id")
        self.last_job_id = state.get("last_job_id")

    def _save(self) -> None:
        """Called with the lock held, after each change."""
        if self.path is not None:
            write_state(
                self.path,
                {
                    "outcomes": list(self._outcomes),
                    "new_experiences": self._new_experiences,
                    "pending_job_id": self.pending_job_id,
                    "last_job_id": self.last_job_id,
                },
            )

    def record_outcome(self, success: bool, experiences: int = 0) -> None:
        """One outcome and the experiences it stored (one state write for both)."""
        with self._lock:
            self._outcomes.append(success)
            self._new_experiences += experiences
            self._save()

    def record_experiences(self, count: int) -> None:
        with self._lock:
            self._new_experiences += count
            self._save()

    @property
    def success_rate(self) -> float | None:
        with self._lock:
            return sum(self._outcomes) / len(self._outcomes) if self._outcomes else None

    def should_adapt(self) -> bool:
        with self._lock:
            return self.enabled and self._rule_holds()

    def _rule_holds(self) -> bool:
        """The paper's rule, whether or not automatic adaptation is enabled (called with the lock held)."""
        return (
            self.pending_job_id is None
            and len(self._outcomes) == self.window
            and sum(self._outcomes) / self.window < self.threshold
            and self._new_experiences > 0
        )

    def job_queued(self, job_id: str) -> None:
        """A job (automatic or requested) now covers the data seen so far."""
        with self._lock:
            self.pending_job_id = job_id
            self.last_job_id = job_id
            self._new_experiences = 0
            self._outcomes.clear()
            self._save()

    def job_finished(self, job_id: str) -> None:
        with self._lock:
            if self.pending_job_id == job_id:
                self.pending_job_id = None
                self._save()

    def adapter_changed(self) -> None:
        with self._lock:
            self._outcomes.clear()
            self._save()

    def state(self) -> TriggerState:
        with self._lock:
            count = len(self._outcomes)
            return TriggerState(
                enabled=self.enabled,
                window=self.window,
                threshold=self.threshold,
                outcomes_in_window=count,
                success_rate=sum(self._outcomes) / count if count else None,
                new_experiences=self._new_experiences,
                pending_job_id=self.pending_job_id,
                last_job_id=self.last_job_id,
                fires=self._rule_holds(),
            )
