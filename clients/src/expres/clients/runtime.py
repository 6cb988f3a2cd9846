"""The robot runtime: any gymnasium-style env driven by the inference service, with a receding horizon.

    from expres.clients.runtime import RobotRuntime, client_act
    runtime = RobotRuntime(client_act(client))  # re-query as the server's `execute_steps` says
    record = runtime.run_episode(env, episode_id="ep-1", seed=7, report=client_report(client))

`client_act(client.act_stream())` sends the same queries over the act stream (one websocket, frames as
bytes) instead of one `POST /v1/act` each.

At control step t the runtime holds a chunk of H actions computed from the frame observed at step q
(the last query). It executes actions q, q+1, ... and asks for a new chunk once `replan_every` of them
(or the whole chunk, if shorter) have run, or the episode has ended. By default (`SERVER`) that is the
answer's own `execute_steps`: what the policy was trained to execute per query. Each query carries the episode id
and the index, in the executed-action sequence, of the first action its chunk will produce, which is
how the service labels that frame when the outcome arrives (paper 4.1: a frame is labelled with the
actions that followed it). The outcome is the env's success label plus every action executed (T x 7).

The runtime knows nothing of HTTP: it takes an `act` callable, so its bookkeeping is testable with a
fake env and a fake policy; `client_act` and `client_report` bind it to an SDK client.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from expres.schemas.defaults import EXECUTE_STEPS

ACTION_DIM = 7
SERVER: Literal["server"] = "server"  # replan as each answer's `execute_steps` says
# Query at every step and execute the weighted mean of every chunk's prediction for that step (ACT's
# temporal ensembling: weights exp(-m * i), i = 0 the oldest prediction, m = ENSEMBLE_DECAY).
ENSEMBLE: Literal["ensemble"] = "ensemble"
ENSEMBLE_DECAY = 0.01  # ACT's m: close to an even mean of the (at most H) predictions of a step
ReplanEvery = int | Literal["server", "ensemble"] | None


@dataclass(frozen=True)
class ActQuery:
    """What the runtime asks the policy at a query step."""

    instruction: str
    image: np.ndarray  # uint8 (H, W, 3)
    state: np.ndarray | None
    episode_id: str | None  # None: a one-off query (routed on its own frame)
    step_index: int
    record: bool = True  # False: the service keeps nothing for an outcome (the episode keeps its route)
    site: str | None = None  # the robot's site; None: the service routes the episode
    steer: bool | None = None  # steering by stored successes: asked for, refused, or None: the service's


@dataclass(frozen=True)
class ActionChunk:
    """The policy's answer: H x 7 actions, and which adapter computed them (None: the base model)."""

    actions: np.ndarray
    adapter_id: str | None = None
    latency_ms: float | None = None
    execute_steps: int | None = None  # what the server says to execute before asking again
    site: str | None = None  # the site the adapter served for (None: the base, by fallback)
    route: str | None = None  # how it was chosen: explicit, routed or fallback
    steered: bool = False  # stored successes steered it


ActFn = Callable[[ActQuery], ActionChunk]


@dataclass(frozen=True)
class Outcome:
    """What the runtime reports when an episode ends."""

    episode_id: str
    success: bool
    executed_actions: np.ndarray  # float32 (T, 7)
    task: str
    domain: str | None


ReportFn = Callable[[Outcome], Any]


class StepEnv(Protocol):
    """The gymnasium calls the runtime uses."""

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]: ...

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]: ...


@dataclass
class EpisodeRecord:
    """Everything an episode produced, for reports, videos and demonstrations."""

    episode_id: str
    task: str
    domain: str | None
    instruction: str
    seed: int | None
    success: bool = False
    steps: int = 0
    executed_actions: np.ndarray = field(default_factory=lambda: np.zeros((0, ACTION_DIM), np.float32))
    query_steps: list[int] = field(default_factory=list)  # step index of every query, in order
    adapter_ids: list[str | None] = field(default_factory=list)  # the adapter behind each query's chunk
    routes: list[tuple[str | None, str | None]] = field(default_factory=list)  # (site, how) per query
    steered: list[bool] = field(default_factory=list)  # per query: whether stored successes steered it
    expert_actions: np.ndarray | None = None  # (T, 7) info["expert_action"] at each executed step
    frames: list[np.ndarray] | None = None  # every observed frame, the final one included
    states: list[np.ndarray] | None = None  # the proprio state with each frame (when the env gives one)
    query_frames: list[np.ndarray] | None = None  # the frames that were sent, one per query
    act_latency_ms: list[float] = field(default_factory=list)
    wall_time_s: float = 0.0
    report: Any = None  # what the report callable returned (e.g. the service's OutcomeResponse)
    intervened: bool = False  # the runtime's `intervene` ended it (an operator took over)

    @property
    def steered_queries(self) -> int:
        return sum(self.steered)

    def summary(self) -> dict[str, Any]:
        """JSON-ready facts of the episode (no arrays)."""
        latencies = self.act_latency_ms
        return {
            "episode_id": self.episode_id,
            "task": self.task,
            "domain": self.domain,
            "seed": self.seed,
            "success": self.success,
            "steps": self.steps,
            "queries": len(self.query_steps),
            "adapter_ids": sorted({a for a in self.adapter_ids if a is not None}),
            "mean_act_ms": float(np.mean(latencies)) if latencies else None,
            "wall_time_s": round(self.wall_time_s, 4),
        }


class ChunkExecutor:
    """Receding horizon, the one home of it: holds the last chunk and says when to query again.

    `due()` is true before the first chunk and once `replan_every` of the current chunk's actions (or
    all of them, if the chunk is shorter or `replan_every` is None) have run; `load` takes a new chunk
    and `next_action` hands out its actions in order. `SERVER` replans as each chunk's `execute_steps`
    (given to `load`) says, the default horizon (`EXECUTE_STEPS`) where it says nothing. `ENSEMBLE` is
    due at every step and hands out, for each step, the weighted mean of what every chunk loaded so far
    predicted for it (temporal ensembling: consecutive chunks that disagree are averaged, not switched
    between).
    """

    def __init__(self, replan_every: ReplanEvery = SERVER) -> None:
        valid_int = isinstance(replan_every, int) and not isinstance(replan_every, bool) and replan_every >= 1
        if replan_every not in (None, SERVER, ENSEMBLE) and not valid_int:
            raise ValueError(
                f"replan_every must be an integer >= 1, {SERVER!r}, {ENSEMBLE!r} or None, "
                f"got {replan_every!r}"
            )
        self.replan_every = replan_every
        self._chunk = np.zeros((0, ACTION_DIM), np.float32)
        self._cursor = 0
        self._budget: int | None = None
        self._step = 0  # actions handed out so far (the ensemble's clock)
        self._predictions: list[
            tuple[int, np.ndarray]
        ] = []  # (step of its first action, chunk), oldest first

    def due(self) -> bool:
        if self.replan_every == ENSEMBLE:
            return True
        length = int(self._chunk.shape[0])
        budget = length if self._budget is None else min(self._budget, length)
        return self._cursor >= budget

    def load(self, chunk: np.ndarray, execute_steps: int | None = None) -> None:
        self._chunk = chunk
        self._cursor = 0
        if self.replan_every == ENSEMBLE:
            self._predictions = [
                (start, c) for start, c in self._predictions if self._step - start < c.shape[0]
            ]
            self._predictions.append((self._step, chunk))
        elif self.replan_every == SERVER:
            self._budget = (
                execute_steps if execute_steps is not None and execute_steps >= 1 else EXECUTE_STEPS
            )
        else:
            self._budget = self.replan_every

    def next_action(self) -> np.ndarray:
        action = self._ensembled() if self.replan_every == ENSEMBLE else self._chunk[self._cursor]
        self._cursor += 1
        self._step += 1
        return action

    def _ensembled(self) -> np.ndarray:
        covering = [
            c[self._step - start] for start, c in self._predictions if self._step - start < c.shape[0]
        ]
        if not covering:
            raise RuntimeError("no loaded chunk predicts this step: load one first")
        weights = np.exp(-ENSEMBLE_DECAY * np.arange(len(covering)))  # oldest first, as ACT
        return (np.tensordot(weights / weights.sum(), np.stack(covering), axes=1)).astype(np.float32)


def receding_horizon(
    chunk_of: Callable[[Any, dict[str, Any]], np.ndarray], replan_every: int | None
) -> Callable[[Any, dict[str, Any]], np.ndarray]:
    """A per-step policy `(obs, info) -> action` from a chunk policy: what the simulator's episode loop
    and in-process evaluation drive (`chunk_of` is asked only when the executor is due)."""
    executor = ChunkExecutor(replan_every)

    def act(obs: Any, info: dict[str, Any]) -> np.ndarray:
        if executor.due():
            executor.load(np.asarray(chunk_of(obs, info), dtype=np.float32))
        return executor.next_action()

    return act


# An operator watching the robot: (the action just executed, the env's info of the state it was chosen
# in) -> take over now.
Intervene = Callable[[np.ndarray, dict[str, Any]], bool]


class RobotRuntime:
    """Runs episodes: query, execute `replan_every` actions of the chunk (`SERVER`, the default: as many
    as the answer's `execute_steps` says), re-query, report the outcome.

    `replan_every=None` executes each chunk whole (open loop over H, the OpenVLA-style behaviour).
    `send_state` passes the env's proprio `state` observation with each query.
    """

    def __init__(
        self,
        act: ActFn,
        replan_every: ReplanEvery = SERVER,
        send_state: bool = True,
        max_steps: int | None = None,
        site: str | None = None,
        steer: bool | None = None,
        intervene: Intervene | None = None,
    ) -> None:
        ChunkExecutor(replan_every)  # validates replan_every
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {max_steps!r}")
        self.act = act
        self.replan_every = replan_every
        self.send_state = send_state
        self.max_steps = max_steps
        self.site = site  # sent with every query; None: the service routes each episode
        self.steer = steer  # sent with every query; None: the service's steering setting
        # Asked after each executed action that did not end the episode: True ends the robot's episode
        # there, unfinished (a failure: an operator took over).
        self.intervene = intervene

    def run_episode(
        self,
        env: StepEnv,
        episode_id: str,
        seed: int | None = None,
        *,
        report: ReportFn | None = None,
        store: bool = True,
        record_expert: bool = False,
        record_frames: bool = False,
        options: dict[str, Any] | None = None,
    ) -> EpisodeRecord:
        """One episode from `env.reset(seed=seed)` until it terminates or is truncated (or `max_steps`).

        `store=False` sends the queries with `record: false` (the service keeps nothing, the episode
        keeps the adapter routed at its first query) and skips the report: an evaluation that must leave
        the memory untouched.
        """
        started = time.perf_counter()
        obs, info = env.reset(seed=seed, options=options)
        instruction = str(info["instruction"])
        task = str(info.get("task", "unknown"))
        domain = info.get("domain")
        record = EpisodeRecord(episode_id, task, None if domain is None else str(domain), instruction, seed)
        frames: list[np.ndarray] | None = [] if record_frames else None
        states: list[np.ndarray] | None = [] if record_frames else None
        query_frames: list[np.ndarray] | None = [] if record_frames else None
        executed: list[np.ndarray] = []
        expert: list[np.ndarray] = []
        executor = ChunkExecutor(self.replan_every)
        while True:
            if frames is not None:
                frames.append(_image_of(obs))
                _keep_state(states, obs)
            if executor.due():
                actions, execute_steps = self._query(
                    obs, instruction, episode_id, store, len(executed), record
                )
                executor.load(actions, execute_steps)
                if query_frames is not None:
                    query_frames.append(_image_of(obs))
            action = executor.next_action()
            if record_expert:
                expert.append(np.asarray(info["expert_action"], dtype=np.float32).reshape(ACTION_DIM))
            acted_in = info
            obs, _, terminated, truncated, info = env.step(action)
            executed.append(action)
            # The operator judges the action in the state it was chosen in; taking over after the step
            # leaves no query unanswered by executed actions.
            record.intervened = bool(
                not (terminated or truncated)
                and self.intervene is not None
                and self.intervene(action, acted_in)
            )
            stop = record.intervened or (self.max_steps is not None and len(executed) >= self.max_steps)
            if terminated or truncated or stop:
                if frames is not None:
                    frames.append(_image_of(obs))
                    _keep_state(states, obs)
                break
        record.success = bool(info.get("success", terminated))
        record.steps = len(executed)
        record.executed_actions = np.stack(executed).astype(np.float32)
        record.expert_actions = np.stack(expert).astype(np.float32) if record_expert else None
        record.frames = frames
        record.states = states if states and len(states) == len(frames or ()) else None
        record.query_frames = query_frames
        if report is not None and store:
            outcome = Outcome(episode_id, record.success, record.executed_actions, task, record.domain)
            record.report = report(outcome)
        record.wall_time_s = time.perf_counter() - started
        return record

    def _query(
        self,
        obs: Any,
        instruction: str,
        episode_id: str,
        store: bool,
        step_index: int,
        record: EpisodeRecord,
    ) -> tuple[np.ndarray, int | None]:
        """The chunk for this frame and how many of its actions the server says to execute."""
        state = None
        if self.send_state and isinstance(obs, dict) and obs.get("state") is not None:
            state = np.asarray(obs["state"], dtype=np.float32)
        answer = self.act(
            ActQuery(instruction, _image_of(obs), state, episode_id, step_index, store, self.site, self.steer)
        )
        actions = np.asarray(answer.actions, dtype=np.float32)
        if actions.ndim != 2 or actions.shape[0] < 1 or actions.shape[1] != ACTION_DIM:
            raise ValueError(
                f"the policy answered an action chunk of shape {actions.shape}; expected (H >= 1, 7)"
            )
        if not np.all(np.isfinite(actions)):
            raise ValueError("the policy answered non-finite actions")
        record.query_steps.append(step_index)
        record.adapter_ids.append(answer.adapter_id)
        record.routes.append((answer.site, answer.route))
        record.steered.append(answer.steered)
        if answer.latency_ms is not None:
            record.act_latency_ms.append(answer.latency_ms)
        return actions, answer.execute_steps


def _image_of(obs: Any) -> np.ndarray:
    image = obs["image"] if isinstance(obs, dict) else obs
    return np.asarray(image)


# --- binding to the SDK ----------------------------------------------------------------------------------
class ActClient(Protocol):
    def act(self, *args: Any, **kwargs: Any) -> Any: ...


class OutcomeClient(Protocol):
    def report_outcome(self, *args: Any, **kwargs: Any) -> Any: ...


def client_act(client: ActClient) -> ActFn:
    """An `ActFn` that asks the inference service through an `ExpresClient` (`POST /v1/act`) or one of
    its act streams (`WS /v1/act/stream`)."""

    def act(query: ActQuery) -> ActionChunk:
        started = time.perf_counter()
        recorded = query.episode_id is not None and query.record
        answer = client.act(
            instruction=query.instruction,
            image=query.image,
            state=None if query.state is None else query.state.tolist(),
            episode_id=query.episode_id,
            step_index=query.step_index if recorded else None,
            record=recorded,
            site=query.site,
            **({} if query.steer is None else {"steer": query.steer}),
        )
        latency_ms = (time.perf_counter() - started) * 1000.0
        route = getattr(answer, "route", None)
        steering = getattr(answer, "steering", None)
        return ActionChunk(
            np.asarray(answer.actions, dtype=np.float32),
            answer.adapter_id,
            latency_ms,
            site=None if route is None else route.site,
            route=None if route is None else route.how,
            steered=steering is not None and steering.weight > 0,
            execute_steps=getattr(answer, "execute_steps", None),
        )

    return act


def client_report(client: OutcomeClient) -> ReportFn:
    """A `ReportFn` that posts the outcome (`POST /v1/episodes/{id}/outcome`) through an `ExpresClient`."""

    def report(outcome: Outcome) -> Any:
        return client.report_outcome(
            outcome.episode_id,
            success=outcome.success,
            executed_actions=outcome.executed_actions.tolist(),
            task=outcome.task,
            domain=outcome.domain,
        )

    return report


def subsample_steps(length: int, every: int) -> Sequence[int]:
    """Frame indices 0, every, 2*every, ... below `length`: the query steps of a demonstration."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    return range(0, length, every)


def _keep_state(states: list[np.ndarray] | None, obs: Any) -> None:
    if states is not None and isinstance(obs, dict) and obs.get("state") is not None:
        states.append(np.asarray(obs["state"], dtype=np.float32))
