"""Receding-horizon bookkeeping of the robot runtime, with a tiny fake env and a fake policy."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from expres.clients.runtime import (
    ENSEMBLE,
    ENSEMBLE_DECAY,
    ActionChunk,
    ActQuery,
    Outcome,
    RobotRuntime,
    client_act,
    client_report,
)


class CounterEnv:
    """Observation = the number of steps taken so far (in the image's first pixel); succeeds at
    `success_at` steps, truncates at `t_max`. The expert label of step t is t * 0.01."""

    def __init__(self, success_at: int | None = None, t_max: int = 20) -> None:
        self.success_at = success_at
        self.t_max = t_max
        self.t = 0
        self.executed: list[np.ndarray] = []
        self.reset_seeds: list[int | None] = []

    def _obs(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        image = np.full((4, 4, 3), self.t, dtype=np.uint8)
        success = self.success_at is not None and self.t >= self.success_at
        info = {
            "instruction": "count",
            "task": "counting",
            "domain": "fake",
            "success": success,
            "expert_action": np.full(7, self.t * 0.01, dtype=np.float32),
        }
        return {"image": image, "state": np.array([self.t], np.float32)}, info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self.t = 0
        self.executed = []
        self.reset_seeds.append(seed)
        return self._obs()

    def step(self, action: np.ndarray):
        self.executed.append(np.asarray(action).copy())
        self.t += 1
        obs, info = self._obs()
        terminated = bool(info["success"])
        truncated = not terminated and self.t >= self.t_max
        return obs, float(terminated), terminated, truncated, info


class ChunkPolicy:
    """Answers a chunk of `horizon` actions whose first column encodes (query step, position in chunk),
    so every executed action says which query produced it and where in the chunk it was."""

    def __init__(self, horizon: int = 8, adapter_id: str | None = None) -> None:
        self.horizon = horizon
        self.adapter_id = adapter_id
        self.queries: list[ActQuery] = []

    def __call__(self, query: ActQuery) -> ActionChunk:
        self.queries.append(query)
        observed_step = int(query.image[0, 0, 0])
        actions = np.zeros((self.horizon, 7), np.float32)
        actions[:, 0] = observed_step * 100 + np.arange(self.horizon)
        return ActionChunk(actions, self.adapter_id, latency_ms=1.0)


def test_requeries_every_r_steps_and_labels_queries_by_executed_step() -> None:
    env, policy = CounterEnv(t_max=10), ChunkPolicy(horizon=8)
    record = RobotRuntime(policy, replan_every=3).run_episode(env, "ep-1", seed=5)
    assert record.query_steps == [0, 3, 6, 9]
    # Each query observed the frame at its own step index: the label the service will attach fits.
    assert [int(q.image[0, 0, 0]) for q in policy.queries] == [0, 3, 6, 9]
    assert [q.step_index for q in policy.queries] == [0, 3, 6, 9]
    assert all(q.episode_id == "ep-1" for q in policy.queries)
    executed = record.executed_actions[:, 0].tolist()
    assert executed == [0, 1, 2, 300, 301, 302, 600, 601, 602, 900]
    np.testing.assert_array_equal(np.stack(env.executed), record.executed_actions)
    assert record.steps == 10 and not record.success
    assert env.reset_seeds == [5]


def test_short_chunk_is_executed_whole_before_requery() -> None:
    env, policy = CounterEnv(t_max=7), ChunkPolicy(horizon=2)
    record = RobotRuntime(policy, replan_every=4).run_episode(env, "ep")
    assert record.query_steps == [0, 2, 4, 6]
    assert record.executed_actions[:, 0].tolist() == [0, 1, 200, 201, 400, 401, 600]


def test_by_default_the_runtime_executes_what_each_answer_says() -> None:
    class SaysTwo(ChunkPolicy):
        def __call__(self, query: ActQuery) -> ActionChunk:
            chunk = super().__call__(query)
            return ActionChunk(chunk.actions, execute_steps=2 if query.step_index < 4 else 3)

    env, policy = CounterEnv(t_max=10), SaysTwo(horizon=8)
    record = RobotRuntime(policy).run_episode(env, "ep")
    assert record.query_steps == [0, 2, 4, 7]  # 2, 2, then 3 as the later answers say
    # An answer that says nothing: the default horizon.
    silent = RobotRuntime(ChunkPolicy(horizon=8)).run_episode(CounterEnv(t_max=9), "ep")
    assert silent.query_steps == [0, 4, 8]


def test_open_loop_executes_whole_chunk() -> None:
    env, policy = CounterEnv(t_max=12), ChunkPolicy(horizon=5)
    record = RobotRuntime(policy, replan_every=None).run_episode(env, "ep")
    assert record.query_steps == [0, 5, 10]


def test_ensemble_queries_every_step_and_executes_the_weighted_mean_of_the_chunks_predictions() -> None:
    """Step t's action: the mean of what every chunk loaded at steps t-H+1..t predicted for t, weighted
    exp(-m i) with i = 0 the oldest (ACT's temporal ensembling)."""
    env, policy = CounterEnv(t_max=6), ChunkPolicy(horizon=3)
    record = RobotRuntime(policy, replan_every=ENSEMBLE).run_episode(env, "ep")
    assert record.query_steps == [0, 1, 2, 3, 4, 5]
    # A chunk queried at step q predicts q * 100 + (t - q) for step t (ChunkPolicy's first column).
    for t, action in enumerate(record.executed_actions[:, 0]):
        predictions = [q * 100 + (t - q) for q in range(max(0, t - 2), t + 1)]
        weights = np.exp(-ENSEMBLE_DECAY * np.arange(len(predictions)))
        assert action == pytest.approx(np.dot(weights, predictions) / weights.sum(), rel=1e-6)
    # Step 4 averages the chunks of steps 2, 3 and 4; the older ones weigh more.
    assert 300 < record.executed_actions[4, 0] < 301
    assert record.executed_actions[4, 0] < np.mean([202, 301, 400])


def test_success_stops_mid_chunk_and_reports_executed_actions() -> None:
    env, policy = CounterEnv(success_at=6, t_max=50), ChunkPolicy(horizon=8)
    reported: list[Outcome] = []
    record = RobotRuntime(policy, replan_every=4).run_episode(env, "ep-s", report=reported.append)
    assert record.success and record.steps == 6
    assert record.query_steps == [0, 4]
    assert len(reported) == 1
    outcome = reported[0]
    assert outcome.episode_id == "ep-s" and outcome.success and outcome.task == "counting"
    assert outcome.domain == "fake"
    assert outcome.executed_actions.shape == (6, 7)
    np.testing.assert_array_equal(outcome.executed_actions, record.executed_actions)


def test_store_false_records_nothing_but_keeps_the_episode_for_routing_and_reports_nothing() -> None:
    env, policy = CounterEnv(t_max=5), ChunkPolicy()
    reported: list[Outcome] = []
    RobotRuntime(policy, site="kitchen").run_episode(env, "ep", store=False, report=reported.append)
    assert all(q.episode_id == "ep" and not q.record and q.site == "kitchen" for q in policy.queries)
    assert reported == []


def test_records_expert_labels_of_each_executed_step_and_frames() -> None:
    env, policy = CounterEnv(t_max=6), ChunkPolicy()
    record = RobotRuntime(policy, replan_every=4).run_episode(
        env, "ep", record_expert=True, record_frames=True
    )
    assert record.expert_actions is not None
    np.testing.assert_allclose(record.expert_actions[:, 0], [0.0, 0.01, 0.02, 0.03, 0.04, 0.05], atol=1e-7)
    assert record.frames is not None and len(record.frames) == 7  # every observation, the final one too
    assert record.query_frames is not None and [int(f[0, 0, 0]) for f in record.query_frames] == [0, 4]


def test_state_is_sent_unless_switched_off() -> None:
    policy = ChunkPolicy()
    RobotRuntime(policy).run_episode(CounterEnv(t_max=2), "a")
    assert policy.queries[0].state is not None and policy.queries[0].state.tolist() == [0.0]
    policy = ChunkPolicy()
    RobotRuntime(policy, send_state=False).run_episode(CounterEnv(t_max=2), "b")
    assert policy.queries[0].state is None


def test_max_steps_cuts_the_episode() -> None:
    record = RobotRuntime(ChunkPolicy(), max_steps=3).run_episode(CounterEnv(t_max=50), "ep")
    assert record.steps == 3


def test_an_operator_who_intervenes_ends_the_episode_after_the_action_it_judged() -> None:
    """The operator sees each executed action with the info of the state it was chosen in; taking over
    ends the robot's episode there, a failure, and every query's chunk start is an executed step."""
    seen: list[tuple[float, float]] = []

    def operator(action: np.ndarray, info: dict[str, Any]) -> bool:
        seen.append((float(action[0]), float(info["expert_action"][0])))
        return len(seen) == 6

    reports: list[Outcome] = []
    policy = ChunkPolicy(horizon=8)
    record = RobotRuntime(policy, replan_every=4, intervene=operator).run_episode(
        CounterEnv(success_at=9), "ep", report=reports.append
    )
    assert record.intervened and not record.success and record.steps == 6
    assert seen == [(a, pytest.approx(0.01 * t)) for t, a in enumerate([0, 1, 2, 3, 400, 401])]
    assert record.query_steps == [0, 4] and all(q.step_index < record.steps for q in policy.queries)
    assert reports[0].success is False and len(reports[0].executed_actions) == 6
    # an episode that ends by itself is never judged at its last step, nor counted as taken over
    finished = RobotRuntime(ChunkPolicy(), intervene=lambda a, i: False).run_episode(
        CounterEnv(success_at=3), "b"
    )
    assert finished.success and not finished.intervened
    truncated = RobotRuntime(ChunkPolicy(), intervene=lambda a, i: True).run_episode(CounterEnv(t_max=1), "c")
    assert truncated.steps == 1 and not truncated.intervened


def test_adapter_ids_are_recorded_per_query() -> None:
    record = RobotRuntime(ChunkPolicy(adapter_id="ad-1"), replan_every=4).run_episode(
        CounterEnv(t_max=8), "ep"
    )
    assert record.adapter_ids == ["ad-1", "ad-1"]
    assert record.summary()["adapter_ids"] == ["ad-1"]


@pytest.mark.parametrize("bad", [np.zeros((0, 7)), np.zeros((4, 6)), np.full((4, 7), np.nan)])
def test_malformed_chunks_are_refused(bad: np.ndarray) -> None:
    def act(_: ActQuery) -> ActionChunk:
        return ActionChunk(bad)

    with pytest.raises(ValueError, match="action|non-finite"):
        RobotRuntime(act).run_episode(CounterEnv(), "ep")


@pytest.mark.parametrize("replan", [0, -1, 2.5, True, "client"])
def test_invalid_replan_interval_is_refused(replan: Any) -> None:
    with pytest.raises(ValueError, match="replan_every"):
        RobotRuntime(ChunkPolicy(), replan_every=replan)


class RecordingClient:
    """Stands in for `ExpresClient`: records the keyword arguments the binding passes."""

    def __init__(self) -> None:
        self.act_calls: list[dict[str, Any]] = []
        self.outcomes: list[tuple[str, dict[str, Any]]] = []

    def act(self, **kwargs: Any) -> Any:
        self.act_calls.append(kwargs)

        class Answer:
            actions = [[0.0] * 7] * 8
            adapter_id = "ad-x"

        return Answer()

    def report_outcome(self, episode_id: str, **kwargs: Any) -> str:
        self.outcomes.append((episode_id, kwargs))
        return "stored"


def test_sdk_binding_passes_episode_step_and_outcome() -> None:
    client = RecordingClient()
    record = RobotRuntime(client_act(client), replan_every=4).run_episode(
        CounterEnv(t_max=6), "ep-9", report=client_report(client)
    )
    assert [call["step_index"] for call in client.act_calls] == [0, 4]
    assert client.act_calls[0]["episode_id"] == "ep-9"
    assert record.report == "stored"
    episode_id, fields = client.outcomes[0]
    assert episode_id == "ep-9" and fields["success"] is False and len(fields["executed_actions"]) == 6
    assert fields["task"] == "counting"
