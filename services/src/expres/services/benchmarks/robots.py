"""The load of the benchmarks: robots that act through the inference service and report outcomes as a
robot's runtime would, and what they left stored.

`Robot` is one robot (a thread): episodes of `steps` acts, then the outcome, retried after a 503's
`Retry-After` until it is acknowledged; its `RobotTally` says what it saw. `expres bench faults` and
`expres bench flood` run robots as threads (`robots`); `expres bench fleet` runs each in its own
process (`robot_process`), so that the robots' client work does not share one interpreter's GIL.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Any

import httpx
import numpy as np

from expres.clients.sdk import (
    Conflict,
    ExpresClient,
    ExpresError,
    MemoryClient,
    NotFound,
    RateLimited,
    ServiceUnavailable,
    TransportError,
    ValidationFailed,
)
from expres.schemas.defaults import EXECUTE_STEPS
from expres.services.benchmarks.trainer import INSTRUCTION


@dataclass
class RobotTally:
    """What one robot thread saw; merged after the run (one per thread, so no locks)."""

    acts: int = 0
    act_failures: list[str] = field(default_factory=list)  # act errors while the inference service was up
    act_refused: int = 0  # no answer while the inference service was down (not a fault)
    outcome_attempts: int = 0
    refusals: int = 0  # 503 answers and missing answers, retried
    refusals_without_retry_after: int = 0
    acknowledged: dict[str, int] = field(default_factory=dict)  # episode -> experiences in the answer
    stored_earlier: list[str] = field(default_factory=list)  # 409 on a retry: the first try was stored
    abandoned: list[str] = field(default_factory=list)  # the inference service restarted mid-episode
    unacknowledged: list[str] = field(default_factory=list)  # no acknowledgement before the deadline
    # Connections that broke after the request went out. Not a fault in itself (a keep-alive connection
    # the server closed while shutting down breaks the same way, before anything ran); an outcome that
    # was stored although its answer never arrived shows up as `stored_earlier` on the retry.
    cut: int = 0
    unexpected: list[str] = field(default_factory=list)
    ack_times: list[float] = field(default_factory=list)
    act_ms: list[float] = field(default_factory=list)  # latency of every answered act
    outcome_ms: list[float] = field(default_factory=list)  # latency of every acknowledged outcome call
    rate_limited: int = 0  # 429 answers (act or outcome), retried after Retry-After


def cut_mid_request(exc: TransportError) -> bool:
    """True when the connection broke after the request went out; False when it was refused or timed
    out connecting (nothing listened). Which of the cut ones had run is read back from the data."""
    return not isinstance(exc.__cause__, (httpx.ConnectError, httpx.ConnectTimeout))


class Robot(threading.Thread):
    """Acts `steps` times per episode through the inference service, then reports the outcome until it
    is acknowledged, as a robot's runtime would: retrying a 503 after its `Retry-After`."""

    def __init__(
        self,
        index: int,
        inference_url: str,
        stop: threading.Event,
        steps: int = 3,
        outcome_deadline_s: float = 60.0,
        api_key: str | None = None,
        pace_s: float = 0.0,  # pause after each act: a robot's control loop, not a load generator's
        timeout_s: float = 15.0,
        name: str = "robot",  # episode ids are f"{name}{index}-ep{n}"
    ) -> None:
        super().__init__(name=f"robot-{index}", daemon=True)
        self.pace_s = pace_s
        self.index = index
        self.url = inference_url
        self.api_key = api_key
        self.stop_event = stop
        self.steps = steps
        self.outcome_deadline_s = outcome_deadline_s
        self.timeout_s = timeout_s
        self.episode_name = name
        self.tally = RobotTally()
        rng = np.random.default_rng(index)
        self.frame = rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
        self.actions = rng.uniform(-0.02, 0.02, size=(steps * EXECUTE_STEPS, 7)).round(5)

    def run(self) -> None:
        with ExpresClient(
            self.url, wire_format="raw", timeout=self.timeout_s, retries=0, api_key=self.api_key
        ) as client:
            episode = 0
            while not self.stop_event.is_set():
                episode_id = f"{self.episode_name}{self.index}-ep{episode}"
                episode += 1
                if self._act(client, episode_id):
                    self._report(client, episode_id)
                else:
                    time.sleep(0.2)

    def _act(self, client: ExpresClient, episode_id: str) -> bool:
        for step in range(self.steps):
            try:
                started = time.perf_counter()
                client.act(INSTRUCTION, self.frame, episode_id=episode_id, step_index=step * EXECUTE_STEPS)
                self.tally.act_ms.append(1000 * (time.perf_counter() - started))
                self.tally.acts += 1
                if self.pace_s:
                    time.sleep(self.pace_s)
            except RateLimited as exc:
                self.tally.rate_limited += 1
                time.sleep(min(exc.retry_after_s or 1.0, 5.0))
                return False
            except TransportError as exc:  # the inference service is down (acts are idempotent reads)
                self.tally.cut += int(cut_mid_request(exc))
                self.tally.act_refused += 1
                return False
            except ExpresError as exc:
                self.tally.act_failures.append(f"act {episode_id}: {exc}")
                return False
        return True

    def _report(self, client: ExpresClient, episode_id: str) -> None:
        deadline = time.monotonic() + self.outcome_deadline_s
        retried = False
        while True:
            self.tally.outcome_attempts += 1
            wait = 0.3
            try:
                started = time.perf_counter()
                answer = client.report_outcome(
                    episode_id,
                    success=self.index % 2 == 0,
                    executed_actions=self.actions,
                    task="bench_task",
                )
                self.tally.outcome_ms.append(1000 * (time.perf_counter() - started))
                self.tally.acknowledged[episode_id] = len(answer.experience_ids)
                self.tally.ack_times.append(time.monotonic())
                return
            except Conflict as exc:
                if retried:  # an earlier attempt was stored and its answer lost: stored once, not twice
                    self.tally.stored_earlier.append(episode_id)
                else:
                    self.tally.unexpected.append(f"outcome {episode_id}: {exc}")
                return
            except RateLimited as exc:
                self.tally.rate_limited += 1
                wait = min(exc.retry_after_s or 1.0, 5.0)
            except ServiceUnavailable as exc:
                self.tally.refusals += 1
                if exc.retry_after_s is None:
                    self.tally.refusals_without_retry_after += 1
                wait = min(exc.retry_after_s or 0.5, 1.0)
            except (NotFound, ValidationFailed):
                # The inference service restarted and no longer holds the episode's frames.
                self.tally.abandoned.append(episode_id)
                return
            except TransportError as exc:
                self.tally.cut += int(cut_mid_request(exc))
                self.tally.refusals += 1
            except ExpresError as exc:
                self.tally.unexpected.append(f"outcome {episode_id}: {exc}")
                return
            retried = True
            if time.monotonic() > deadline:
                self.tally.unacknowledged.append(episode_id)
                return
            time.sleep(wait)


def merge_tallies(tallies: list[RobotTally]) -> RobotTally:
    total = RobotTally()
    for tally in tallies:
        for name, value in asdict(tally).items():
            if isinstance(value, int):
                setattr(total, name, getattr(total, name) + value)
            elif isinstance(value, dict):
                getattr(total, name).update(value)
            else:
                getattr(total, name).extend(value)
    total.ack_times.sort()
    return total


@contextmanager
def robots(inference_url: str, count: int) -> Iterator[list[Robot]]:
    stop = threading.Event()
    robots = [Robot(i, inference_url, stop) for i in range(count)]
    for robot in robots:
        robot.start()
    try:
        yield robots
    finally:
        stop.set()
        for robot in robots:
            robot.join(timeout=120)


def robot_process(index: int, url: str, seconds: float, steps: int, results: Any, name: str) -> None:
    """A robot in a process of its own (a `multiprocessing` target): acts and reports for `seconds`,
    then puts its tally (as a dict) on `results`."""
    stop = threading.Event()
    robot = Robot(index, url, stop, steps=steps, timeout_s=30.0, name=name)
    robot.start()
    time.sleep(seconds)
    stop.set()
    robot.join()
    results.put(asdict(robot.tally))


def steps_by_episode(memory: MemoryClient) -> dict[str, list[int]]:
    """Every stored experience's step index, by episode (one pass over the memory)."""
    steps: dict[str, list[int]] = {}
    for item in memory.iter_experiences():
        steps.setdefault(item.episode_id, []).append(item.step_index)
    return steps


def count_by_episode(memory: MemoryClient) -> dict[str, int]:
    """Stored experiences per episode (one pass over the memory)."""
    return {episode: len(steps) for episode, steps in steps_by_episode(memory).items()}


def stored_once(memory_url: str, tally: RobotTally) -> dict[str, Any]:
    """Every acknowledged outcome stored with the experiences its answer listed, no (episode, step) twice."""
    with MemoryClient(memory_url, timeout=60.0) as memory:
        by_episode = steps_by_episode(memory)
    duplicated = [e for e, steps in by_episode.items() if len(steps) != len(set(steps))]
    missing = [e for e, n in tally.acknowledged.items() if len(by_episode.get(e, [])) != n]
    missing += [e for e in tally.stored_earlier if e not in by_episode]
    return {"stored_episodes": len(by_episode), "duplicated": duplicated, "missing": missing}
