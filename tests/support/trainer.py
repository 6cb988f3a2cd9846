"""What the trainer's tests and the suites that run a trainer share: stored episodes to adapt on, a
reporter that records what a run reported, and the fast training overrides."""

from __future__ import annotations

from typing import Any

import numpy as np

from expres.clients.sdk import MemoryClient
from expres.clients.sdk.images import encoder_frame
from expres.services.policy.embedded import EmbeddedPolicy
from tests.support.policy import CHUNK, INSTRUCTION, STATE_DIM

FAST = {"epochs": 1, "grad_accumulation": 2}


def store_episodes(
    memory: MemoryClient,
    policy: EmbeddedPolicy,
    successes: int,
    failures: int,
    steps: int = 3,
    seed: int = 0,
    task: str = "cube",
    source: str | None = None,
    frames: bool = False,
) -> list[str]:
    """Episodes of `steps` experiences each, embeddings clustered per episode; returns their ids.
    Successes are demonstrations and failures the robot's, unless `source` names one for all. With
    `frames`, each experience is a random 40x40 frame stored with the policy's embedding of it."""
    rng = np.random.default_rng(seed)
    items: list[dict[str, Any]] = []
    episodes = []
    for index in range(successes + failures):
        success = index < successes
        episode = f"{task}-{seed}-{'s' if success else 'f'}{index}"
        episodes.append(episode)
        centre = rng.normal(size=policy.embed_dim)
        for step in range(steps):
            embedding = centre + 0.1 * rng.normal(size=policy.embed_dim)
            frame = rng.integers(0, 256, size=(40, 40, 3), dtype=np.uint8) if frames else None
            if frame is not None:
                embedding = policy.embed(frame[None])[0]
            chunk = rng.uniform(-0.05, 0.05, size=(CHUNK, 7))
            chunk[:, 6] = 1.0
            items.append(
                {
                    "embedding": (embedding / np.linalg.norm(embedding)).tolist(),
                    "encoder_id": policy.encoder_id,
                    "instruction": INSTRUCTION,
                    "instruction_tokens": policy.tokenize(INSTRUCTION),
                    "task": task,
                    "domain": "target",
                    "episode_id": episode,
                    "step_index": step * 4,
                    "action_chunk": chunk.tolist(),
                    "state": rng.normal(size=STATE_DIM).tolist(),
                    "success": success,
                    "source": source or ("demonstration" if success else "policy"),
                    **({} if frame is None else {"frame": encoder_frame(frame).model_dump()}),
                }
            )
    memory.insert_experiences(items)
    return episodes


class RecordingReporter:
    """A trainer reporter that records the stages and metrics of a run; with `stop_after`, it asks the
    run to stop once more than that many training stages were reported."""

    def __init__(self, stop_after: int | None = None) -> None:
        self.stages: list[tuple[str, int, int]] = []
        self.values: dict[str, Any] = {}
        self.stop_after = stop_after

    def stage(self, message: str, step: int = 0, total: int = 0) -> None:
        self.stages.append((message, step, total))

    def metrics(self, values: dict[str, Any], urgent: bool = False) -> None:
        self.values.update(values)

    def should_stop(self) -> bool:
        trained = [s for s in self.stages if s[0] == "training"]
        return self.stop_after is not None and len(trained) > self.stop_after
