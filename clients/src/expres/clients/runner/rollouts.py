"""Episodes of an experiment: expert demonstrations posted to the service, and policy rollouts through
the robot runtime. Environments are kept per (task, domain) for the whole run (a domain switch that
changes the scene's structure recompiles the model, so reusing them saves a compile per episode)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from expres.clients.runtime import (
    EpisodeRecord,
    Intervene,
    ReplanEvery,
    RobotRuntime,
    client_act,
    client_report,
    subsample_steps,
)

# The simulated operator's sense of "moving against": the expert's own step must be at least this long
# (metres) for its direction to mean anything (it slows to a stop at each waypoint).
DRIFT_MIN_MOVE = 0.005
DEMO_RETRIES = 3  # expert seeds tried (i, i + 100, i + 200) before a demonstration is given up
RETRY_STRIDE = 100


class EnvPool:
    """One simulator env per (task, domain), created on first use and closed together."""

    def __init__(self, image_size: int) -> None:
        self.image_size = image_size
        self._envs: dict[tuple[str, str], Any] = {}

    def get(self, task: str, domain: str) -> Any:
        key = (task, domain)
        if key not in self._envs:
            from expres.clients.sim import make_env

            self._envs[key] = make_env(task=task, domain=domain, image_size=self.image_size)
        return self._envs[key]

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


@dataclass
class DriftWatch:
    """The run's simulated operator (`takeover_drift`): takes over once the robot has, `patience` steps
    in a row, moved against the direction the expert would move in, or held the gripper the other way
    (HG-DAgger's gate: the expert intervenes where the novice goes wrong, not after it has failed).
    One per episode."""

    patience: int
    streak: int = 0

    def __call__(self, action: np.ndarray, info: dict[str, Any]) -> bool:
        moving, gripper = against_expert(action, np.asarray(info["expert_action"], dtype=np.float32))
        self.streak = self.streak + 1 if moving or gripper else 0
        return self.streak >= self.patience


def against_expert(action: np.ndarray, expert: np.ndarray) -> tuple[bool, bool]:
    """(the action moves against the expert's direction, its gripper command is the other way)."""
    towards = expert[:3]
    moving = float(np.linalg.norm(towards)) >= DRIFT_MIN_MOVE and float(action[:3] @ towards) < 0
    return moving, bool(np.sign(action[6]) * np.sign(expert[6]) < 0)


@dataclass
class DemoResult:
    episode_id: str
    task: str
    domain: str
    env_seed: int
    success: bool
    steps: int
    experiences: int

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def post_demonstration(
    client: Any, pool: EnvPool, task: str, domain: str, env_seed: int, episode_id: str, frame_every: int
) -> DemoResult:
    """Runs the scripted expert from `env_seed` (retrying a failed one on the next seeds of its block)
    and posts the successful demonstration: frames and states every `frame_every` steps, every action."""
    from expres.clients.sim import run_expert_episode

    env = pool.get(task, domain)
    demo: dict[str, Any] = {}
    seed = env_seed
    for attempt in range(DEMO_RETRIES):
        seed = env_seed + attempt * RETRY_STRIDE
        demo = run_expert_episode(task, domain, seed, image_size=pool.image_size, env=env)
        if demo["success"]:
            break
    if not demo["success"]:
        return DemoResult(episode_id, task, domain, seed, False, len(demo["actions"]), 0)
    return _post(client, demo, task, domain, seed, episode_id, frame_every)


def post_takeover(
    client: Any, pool: EnvPool, task: str, domain: str, env_seed: int, episode_id: str, frame_every: int
) -> DemoResult:
    """An operator takes over the episode the robot left unfinished in `pool`'s env (the scripted
    expert drives on from that state) and, when it succeeds, posts what it did from there as a
    demonstration: a corrective label for exactly the state where the robot was going wrong."""
    from expres.clients.sim import expert_takeover

    demo = expert_takeover(pool.get(task, domain))
    if not demo["success"]:
        return DemoResult(episode_id, task, domain, env_seed, False, len(demo["actions"]), 0)
    return _post(client, demo, task, domain, env_seed, episode_id, frame_every)


def _post(
    client: Any,
    demo: dict[str, Any],
    task: str,
    domain: str,
    env_seed: int,
    episode_id: str,
    frame_every: int,
) -> DemoResult:
    steps = len(demo["actions"])
    indices = list(subsample_steps(steps, frame_every))
    answer = client.post_demonstration(
        instruction=demo["instruction"],
        task=task,
        domain=domain,
        frames=[demo["images"][i] for i in indices],
        actions=np.asarray(demo["actions"], dtype=np.float32),
        step_indices=indices,
        states=np.asarray(demo["states"], dtype=np.float32)[indices],
        episode_id=episode_id,
    )
    return DemoResult(episode_id, task, domain, env_seed, True, steps, len(answer.experience_ids))


def rollout(
    client: Any,
    pool: EnvPool,
    task: str,
    domain: str,
    env_seed: int,
    episode_id: str,
    replan_every: ReplanEvery,
    store: bool,
    record_frames: bool = False,
    site: str | None = None,
    steer: bool | None = None,
    max_steps: int | None = None,
    intervene: Intervene | None = None,
) -> EpisodeRecord:
    """One policy episode through the inference service; `store` reports its outcome (memory write).
    `site` names the robot's site on every query; None: the service routes the episode. `steer` asks
    every query for steering by stored successes or against it (None: the service's setting).
    `max_steps` ends the robot's episode there, unfinished (a failure), with the env left as it stands;
    so does `intervene` (an operator) when it says so."""
    runtime = RobotRuntime(
        client_act(client),
        replan_every=replan_every,
        site=site,
        steer=steer,
        max_steps=max_steps,
        intervene=intervene,
    )
    return runtime.run_episode(
        pool.get(task, domain),
        episode_id,
        seed=env_seed,
        report=client_report(client) if store else None,
        store=store,
        record_frames=record_frames,
    )
