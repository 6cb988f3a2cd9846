"""Settings of `expres pretrain`; the defaults are the recipe that produced the shipped checkpoint."""

from __future__ import annotations

import dataclasses
from dataclasses import field
from typing import Annotated, Any

from pydantic import Field, NonNegativeInt, PositiveInt
from pydantic.dataclasses import dataclass

from expres.clients.sim.domains import CameraRandomization
from expres.schemas.defaults import EXECUTE_STEPS
from expres.services.policy.augment import AugmentConfig
from expres.services.policy.config import PolicyConfig


# A pydantic dataclass: ranges come from the annotations; `validate` holds the rules across fields. The
# model's own configs (architecture) and the simulator's camera keep their own checks.
@dataclass(frozen=True)
class PretrainConfig:
    tasks: tuple[str, ...] = ()  # empty: every simulator task
    domain: str = "source"
    # The defaults are the recipe of the shipped checkpoint (its report: pretrain_report/):
    # 1000 demonstrations and one long end-to-end stage; stage B is off (it lowered success when tried).
    clean_episodes_per_task: NonNegativeInt = 140  # scripted expert, seeds [0, n)
    noisy_episodes_per_task: NonNegativeInt = (
        60  # DART: executed-motion noise, clean labels, seeds after the clean ones
    )
    noise: float = 0.1  # std of the executed-motion noise, fraction of each action bound
    # Each training episode's camera pose jittered around the domain's: the camera
    # offset was the costliest part of the `target` shift for an encoder that only ever saw one pose.
    camera: CameraRandomization = field(default_factory=lambda: CameraRandomization(0.04, 4.0))
    architecture: PolicyConfig = field(default_factory=PolicyConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    # Stage A: encoder + trunk + auxiliary object-position head, end to end on augmented frames.
    steps: NonNegativeInt = 20000  # an upper bound: the stage also ends after stage_a_minutes
    stage_a_minutes: float | None = 50.0
    batch_size: PositiveInt = 32
    learning_rate: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 200
    aux_weight: float = 1.0  # object positions from the embedding (pre-training only)
    state_dropout: Annotated[float, Field(ge=0, lt=1)] = (
        0.1  # so the policy still acts when a robot sends no proprio state
    )
    # Stage B: encoder frozen, trunk trained on cached embeddings of augmented frames (what adaptation sees).
    frozen_steps: NonNegativeInt = 0  # 20000 with stage_b_minutes 10 was the first recipe's stage B
    stage_b_minutes: float | None = 10.0
    frozen_batch_size: PositiveInt = 256
    frozen_learning_rate: float = 3e-4
    frozen_augmentations: int = 1  # augmented copies of every frame besides the clean one
    # DAgger: roll out the policy, label the visited states with the expert, train on them too.
    dagger_rounds: NonNegativeInt = 0
    dagger_episodes_per_task: int = 20
    dagger_steps: int = 20000  # an upper bound: each round's training also ends after dagger_minutes
    dagger_minutes: float | None = 8.0
    execute_steps: PositiveInt = EXECUTE_STEPS
    eval_episodes: PositiveInt = 4  # per task at every evaluation point of the success-vs-time curve
    midpoint_eval: bool = True  # an extra evaluation point halfway through stage A (the curve's middle)
    workers: PositiveInt = 2
    seed: int = 0
    max_minutes: float = 58.0  # the training loops stop early (and say so) past this wall time

    def validate(self) -> PretrainConfig:
        self.architecture.validate()
        if self.clean_episodes_per_task + self.noisy_episodes_per_task < 1:
            raise ValueError("at least one demonstration per task is needed")
        if not 1 <= self.execute_steps <= self.architecture.action.chunk_size:
            raise ValueError(f"execute_steps must be in [1, {self.architecture.action.chunk_size}]")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def tiny_pretrain_config(**overrides: Any) -> PretrainConfig:
    """A configuration that runs end to end in well under a minute (tests, CI smoke runs)."""
    from expres.services.policy.config import ActionConfig, EncoderConfig, TrunkConfig

    architecture = PolicyConfig(
        encoder=EncoderConfig(
            image_size=32, channels=(8, 16), semantic_dim=24, spatial_dim=8, keypoint_stage=0
        ),
        trunk=TrunkConfig(d_model=32, n_layers=1, n_heads=2, mlp_ratio=2, embedding_tokens=1, hidden_dim=16),
        action=ActionConfig(chunk_size=4, n_bins=32),
    )
    values: dict[str, Any] = {
        "tasks": ("knock_over_can",),
        "clean_episodes_per_task": 2,
        "noisy_episodes_per_task": 0,
        "architecture": architecture,
        "steps": 30,
        "batch_size": 16,
        "warmup_steps": 5,
        "frozen_steps": 20,
        "frozen_batch_size": 32,
        "frozen_augmentations": 1,
        "execute_steps": EXECUTE_STEPS,
        "eval_episodes": 1,
        "midpoint_eval": False,
        "dagger_episodes_per_task": 2,
        "dagger_steps": 10,
        "dagger_minutes": None,
        "stage_a_minutes": None,
        "stage_b_minutes": None,
        "workers": 1,
    }
    values.update(overrides)
    return PretrainConfig(**values)
