"""What one adaptation job runs with: the policy's `AdaptationConfig` plus the trainer's own knobs
(batch construction and the forgetting gate), each overridable per job and per deployment.

Methods map to the paper's ablations as follows (the loss switches live in `AdaptationConfig`, the
data switches in the memory service's batch request):

  full            retrieval-augmented batches (3 successes + 2 failures by p_i), L_BC + 0.3 L_THCL
  no_contrastive  -C: lambda = 0; batches as in `full`
  no_retrieval    -R: `retrieval: false`, the buffers sampled uniformly instead of by similarity
  no_replay       -E: `replay: false`, samples only from the current cycle's data
  naive           plain LoRA behaviour cloning on the new data: anchors only, no memory, no THCL

A job's values come in layers: the dataclass defaults (the paper's recipe, preset `paper`), then, for
preset `default`, the base checkpoint's own tuned values (`adaptation_defaults` in its config.json),
then the deployment's overrides, then the job's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from expres.schemas.jobs import AdaptationSpec
from expres.services.policy.adaptation import AdaptationConfig, EncoderTraining
from expres.services.policy.augment import AugmentConfig


@dataclass(frozen=True)
class TrainerKnobs:
    n_success: int = 3  # retrieved successes per anchor (paper: 3)
    n_failure: int = 2  # retrieved failures per anchor (paper: 2)
    k: int | None = None  # top-k per buffer; None: the paper's min(5, |B|/10)
    exclude_same_episode: bool = True  # an anchor's own episode never serves as its positive
    same_task: bool = False  # retrieve only the anchor's own task (the paper leaves it to similarity)
    n_replay: int = 0  # earlier cycles' successes replayed uniformly per anchor (experience replay)
    # Every experience of the data is an anchor (paper: "each trajectory in collected data"); False: only
    # successes are, and failures serve as THCL's retrieved negatives (a failure anchor adds nothing but
    # the successes retrieved for it to L_BC, most of the batches when the robot mostly fails).
    failure_anchors: bool = True
    # The robot's own successes are anchors beside the demonstrations; False: only demonstrations (an
    # expert's, an operator's takeovers) are, and the robot's episodes serve retrieval and the gate. A
    # 30-50% policy's successes are partly luck, and cloning them pulls the adapter from the expert.
    robot_success_anchors: bool = True
    # The site's demonstrations are anchors of every job, whichever episodes it was asked to train on:
    # a later cycle's adapter, trained on the robot's own successes alone, drifts from the expert.
    demo_anchors: bool = False
    # Start from the site's serving adapter (when its LoRA shape matches) instead of a fresh LoRA: a
    # later cycle refines what serves rather than relearning it from the round's data alone.
    warm_start: bool = False
    # The encoder learns the site too, at this peak learning rate (null: it stays frozen, the paper's
    # recipe), from the frames the memory keeps beside the embeddings (the inference service's
    # `keep_frames`); experiences stored without a frame go in with their embedding.
    encoder_lr: float | None = None
    encoder_augment: bool = True  # the pre-training's augmentations on each frame the encoder learns from
    # Whose frames the encoder learns from: `all` the records of the batches (anchors, retrieved and
    # replayed), `anchors` the job's anchors only (the others go in with their embedding): a retrieval
    # batch's encoder passes then cost what a naive job's do.
    encoder_frames: Literal["all", "anchors"] = "all"
    gate_epsilon: float = 0.05  # allowed rise of mean L_BC (nats) on held-out successes: F(T) <= epsilon
    gate_z: float = (
        2.0  # ... or z standard errors of the per-episode rise, if larger (expres.services.trainer.gate)
    )
    holdout_fraction: float = 0.2  # share of the new success episodes held out of training for the gate
    holdout_min_episodes: int = 5  # fewer new success episodes than this: none held out
    max_gate_records: int = 512  # earlier-cycle successes scored by the gate (a random sample beyond)
    max_anchors: int = 100_000

    def __post_init__(self) -> None:
        for name in ("n_success", "n_failure", "n_replay"):
            if not 0 <= getattr(self, name) <= 100:
                raise ValueError(f"{name} must be in [0, 100], got {getattr(self, name)!r}")
        if self.encoder_lr is not None and not (
            isinstance(self.encoder_lr, int | float)
            and not isinstance(self.encoder_lr, bool)
            and 0 < self.encoder_lr <= 1
        ):
            raise ValueError(f"encoder_lr must be in (0, 1] or null, got {self.encoder_lr!r}")
        if self.encoder_frames not in ("all", "anchors"):
            raise ValueError(f"encoder_frames must be 'all' or 'anchors', got {self.encoder_frames!r}")
        if self.k is not None and not 1 <= self.k <= 1000:
            raise ValueError(f"k must be in [1, 1000] or null, got {self.k!r}")
        if not self.gate_epsilon >= 0:
            raise ValueError(f"gate_epsilon must be >= 0, got {self.gate_epsilon!r}")
        if not 0 <= self.gate_z <= 10:
            raise ValueError(f"gate_z must be in [0, 10], got {self.gate_z!r}")
        if not 0 <= self.holdout_fraction < 1:
            raise ValueError(f"holdout_fraction must be in [0, 1), got {self.holdout_fraction!r}")
        for name in ("holdout_min_episodes", "max_gate_records", "max_anchors"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class JobConfig:
    adaptation: AdaptationConfig
    knobs: TrainerKnobs

    @property
    def method(self) -> str:
        return self.adaptation.method

    @property
    def retrieval(self) -> bool:
        return self.method != "no_retrieval"

    @property
    def replay(self) -> bool:
        return self.method != "no_replay"

    @property
    def uses_memory(self) -> bool:
        return self.method != "naive"

    @property
    def encoder_training(self) -> EncoderTraining | None:
        """What `adapt` trains the encoder with (None: the encoder stays frozen)."""
        if self.knobs.encoder_lr is None:
            return None
        augmentation = AugmentConfig() if self.knobs.encoder_augment else None
        return EncoderTraining(float(self.knobs.encoder_lr), augmentation)

    def to_dict(self) -> dict[str, Any]:
        return {"adaptation": self.adaptation.to_dict(), "trainer": dataclasses.asdict(self.knobs)}


ADAPTATION_FIELDS = frozenset(f.name for f in dataclasses.fields(AdaptationConfig)) - {"method"}
KNOB_FIELDS = frozenset(f.name for f in dataclasses.fields(TrainerKnobs))


def job_config(
    spec: AdaptationSpec,
    deployment: Mapping[str, Any] | None = None,
    policy_defaults: Mapping[str, Any] | None = None,
) -> JobConfig:
    """The config of a job (layers in the module docstring). Raises ValueError naming an unknown or
    invalid setting."""
    layers = {
        "checkpoint's adaptation_defaults": dict(policy_defaults or {}) if spec.preset == "default" else {},
        "deployment overrides": dict(deployment or {}),
        "job overrides": dict(spec.overrides),
    }
    for where, values in layers.items():
        unknown = sorted(set(values) - ADAPTATION_FIELDS - KNOB_FIELDS)
        if unknown:
            raise ValueError(
                f"unknown setting(s) {unknown} in the {where}; valid: "
                f"{sorted(ADAPTATION_FIELDS | KNOB_FIELDS)} (the method is the job's `method`, not an override)"
            )
    merged = {key: value for values in layers.values() for key, value in values.items()}
    try:
        adaptation = AdaptationConfig(method=spec.method).with_overrides(
            {key: value for key, value in merged.items() if key in ADAPTATION_FIELDS}
        )
        knobs = TrainerKnobs(**{key: value for key, value in merged.items() if key in KNOB_FIELDS})
    except TypeError as exc:
        raise ValueError(f"invalid setting: {exc}") from exc
    return JobConfig(adaptation, knobs)
