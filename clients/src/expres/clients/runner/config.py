"""What an experiment run does: tasks, domains, episode counts, methods, sweeps; the quick and full presets.

The episode counts are the knobs that decide both the statistical power and the duration. `quick` is
sized so that one seed finishes in <= 15 minutes on a 2-core CPU machine, service start-up included;
`full` follows the paper's protocol in form (12 demonstrations, in-distribution and OOD trials per task)
at counts a CPU run can afford. See `docs` in `results.md`: the counts are printed with every report.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import field
from typing import Annotated, Any, Literal

from pydantic import Field, NonNegativeInt, PositiveInt
from pydantic.dataclasses import dataclass

from expres.clients.runtime import SERVER
from expres.schemas.jobs import ADAPTATION_METHODS, AdaptationPreset

TASKS: tuple[str, ...] = (
    "place_mug_in_bowl",
    "stack_bowls",
    "push_bowl_to_glass",
    "knock_over_can",
    "move_can_next_to_can",
)
# Paper Table 3: each task's out-of-distribution variant of the deployment environment.
OOD_DOMAIN: dict[str, str] = {
    "place_mug_in_bowl": "ood_background",
    "stack_bowls": "ood_objects",
    "push_bowl_to_glass": "ood_reflective",
    "knock_over_can": "ood_size",
    "move_can_next_to_can": "ood_appearance",
}
TASK_LABELS: dict[str, tuple[str, str]] = {  # (in-distribution row, OOD row) of the paper's table
    "place_mug_in_bowl": ("Place white mug in bowl", "Place mug (new bg)"),
    "stack_bowls": ("Stack all bowls", "Stack bowls (unseen)"),
    "push_bowl_to_glass": ("Push bowl near glass", "Push bowl (new bg)"),
    "knock_over_can": ("Knock pringles can", "Knock can (diff size)"),
    "move_can_next_to_can": ("Move 7UP next to Pepsi", "Move Diet 7UP"),
}
SOURCE_DOMAIN = "source"
TARGET_DOMAIN = "target"

Split = Literal["in_distribution", "ood", "source"]
SPLITS: tuple[Split, ...] = ("in_distribution", "ood", "source")
BASE = "base"
# A model evaluated a second time with steering by the site's stored successes (`expres.services.
# inference.steering`): `base+steer`, `full+steer`.
STEERED = "+steer"
# Unit kind of the online loop's steered evaluations (`s0/online/full/c2/eval-steer/...`).
ONLINE_STEERED_EVAL = "eval-steer"
# Ablations first, the full method last, as in the paper's tables.
# The report's order: from plain fine-tuning up to the full method.
METHODS: tuple[str, ...] = tuple(reversed(ADAPTATION_METHODS))
METHOD_LABELS: dict[str, str] = {
    "base": "Base (no adaptation)",
    "naive": "Naive LoRA FT (-CRE)",
    "no_replay": "ExpReS (-E)",
    "no_retrieval": "ExpReS (-R)",
    "no_contrastive": "ExpReS (-C)",
    "full": "ExpReS (full)",
}
# What `--online` compares unless told `--methods`: plain fine-tuning against the full method.
ONLINE_METHODS: tuple[str, ...] = ("naive", "full")
SweepName = Literal["beta", "k"]
VARIANT_NAME = re.compile(r"[A-Za-z0-9_]{1,40}")
OnlineAnchors = Literal["site", "cycle"]
# How evaluation episodes reach an adapter: `routed`, as a fleet's robots do, naming no site (the memory
# routes each episode); `global`, every episode names the adapted site, so its adapter serves everywhere
# (one shared adapter, the comparison).
Routing = Literal["routed", "global"]
# How the online loop's gate-passed adapters come to serve: `canary`, on half of the next round's
# episodes until their outcomes promote or roll them back; `gate`, at once (the gate alone).
OnlinePromotion = Literal["canary", "gate"]
# Attempts a round may add per task while a canary is undecided (the rule decides by 60 per arm), on
# layouts of their own: attempt indices from CANARY_ATTEMPT_BASE on, apart from the planned rounds'.
CANARY_EXTRA_ATTEMPTS = 60
CANARY_ATTEMPT_BASE = 400
SteeringMode = Literal["on", "auto"]
SeedPlanName = Literal[
    "evaluation", "validation"
]  # `validation`: the tuning layouts (expres.clients.runner.seeds)
# Paper Table 2 grids, and the adaptation setting each one overrides.
SWEEP_VALUES: dict[str, tuple[float, ...]] = {"beta": (0.5, 0.75, 1.0, 1.25, 1.5), "k": (1, 3, 5, 7, 10)}
SWEEP_OVERRIDE: dict[str, str] = {"beta": "threshold", "k": "k"}


# Receding horizon of the run's robots: every R actions, "server" (as each answer's `execute_steps`
# says), or "ensemble" (a query at every step, the chunks' predictions for it averaged).
RunReplanEvery = Annotated[int, Field(ge=1)] | Literal["server", "ensemble"]


# The configs are pydantic dataclasses: types, ranges and choices are checked from the annotations;
# `__post_init__` holds only the rules that relate several fields.
@dataclass(frozen=True)
class EpisodeCounts:
    source_demos_per_task: NonNegativeInt  # step 0: the replay buffer's prior tasks (source domain)
    target_demos: NonNegativeInt  # step 2: expert demonstrations in the target domain, spread over the tasks
    attempts_per_task: NonNegativeInt  # step 2: the base robot's own tries in target, reported as outcomes
    eval_in_distribution: PositiveInt  # per task, target domain
    eval_ood: NonNegativeInt  # per task, its paired OOD domain
    eval_source: NonNegativeInt  # per task, source domain (forgetting)
    retrieval_probes_per_task: NonNegativeInt  # OOD episodes stored briefly to measure retrieval quality


# The quick run adapts from the full protocol's data (the adaptation defaults were tuned on it: 4 source
# demonstrations per task behind replay, 4 attempts per task) and spends its evaluation budget on the
# target domain: 10 episodes per task (50 per model, a standard error of ~7 points on one rate; 4 per task
# left +-11 points, more than the gain it exists to show).
QUICK_COUNTS = EpisodeCounts(
    source_demos_per_task=4,
    target_demos=12,
    attempts_per_task=4,
    eval_in_distribution=10,
    eval_ood=2,
    eval_source=4,
    retrieval_probes_per_task=1,
)
FULL_COUNTS = EpisodeCounts(
    source_demos_per_task=4,
    target_demos=12,
    attempts_per_task=4,
    eval_in_distribution=20,
    eval_ood=10,
    eval_source=6,
    retrieval_probes_per_task=2,
)


@dataclass(frozen=True)
class ExperimentConfig:
    counts: EpisodeCounts = FULL_COUNTS
    seeds: PositiveInt = 3
    tasks: tuple[str, ...] = TASKS
    methods: tuple[str, ...] = METHODS
    sweep: SweepName | None = None
    # "server": as many actions per query as each answer's `execute_steps` says (the checkpoint's horizon)
    replan_every: RunReplanEvery = SERVER
    image_size: int = 224
    # Every frame of a demonstration is posted: an expert recording has them all, and the adaptation
    # defaults were tuned with them.
    demo_frame_every: PositiveInt = 1
    overrides: dict[str, Any] = field(default_factory=dict)  # adaptation hyper-parameters for every job
    adaptation_timeout_s: float = 900.0
    videos: int = 2  # rollout videos per evaluated model (first in-distribution episodes)
    keep_rollouts: bool = False  # every evaluation episode into run_dir/rollouts, a LeRobotDataset
    preset: str = "full"
    adaptation_preset: AdaptationPreset = "default"  # the jobs' preset: `default` (tuned) or `paper`
    # > 0: the online loop (paper 4.5) instead of one-shot adaptation: this many adaptation cycles, each
    # after a round of `attempts_per_task` attempts per task (one more round measures the last adapter).
    online_cycles: Annotated[int, Field(ge=0, le=20)] = 0
    # What an online adaptation trains on: `cycle` (the paper's Algorithm 1), only the last round's
    # episodes, the earlier ones reaching it through retrieval and replay alone; `site`, every episode
    # stored at the site so far (the 12 demonstrations and every round's attempts). On validation seeds
    # `site` ended lower (docs/adaptation.md, "The online loop"), so `cycle` is the default.
    online_anchors: OnlineAnchors = "cycle"
    seed_plan: SeedPlanName = "evaluation"  # `validation`: disjoint layouts for tuning
    routing: Routing = "routed"
    online_promotion: OnlinePromotion = "canary"
    # Models (of `models`) evaluated once more with every query steered by the site's stored successes,
    # after the site's data is stored; every other evaluation asks for no steering.
    steer: tuple[str, ...] = ()
    # The inference service's steering settings for the run (EXPRES_STEERING_<NAME>), recorded with it.
    steering: dict[str, float] = field(default_factory=dict)
    # How the steered arms ask: `on`, every query steered (`steer: true`); `auto`, as the service's
    # `auto` mode decides from the site's reported outcomes and what serves it (`steer` left unset).
    steering_mode: SteeringMode = "on"
    # More adapted models beside the methods, each a method with overrides of its own on top of
    # `overrides`, trained on the same data and evaluated on the same layouts: `METHOD@NAME` ->
    # {setting: value}, e.g. {"full@d3": {"demo_weight": 3}} (a validation comparison in one run).
    variants: dict[str, dict[str, Any]] = field(default_factory=dict)
    # An operator watching the site's stored attempts (never evaluations): an attempt not finished
    # within this many control steps is ended there, a failure of the robot, and the scripted expert
    # takes over from that state; a completed takeover is posted as a demonstration (HG-DAgger's
    # intervention: a corrective label where the robot went wrong). None: no operator.
    takeover_after: Annotated[int, Field(ge=1, le=99)] | None = None
    # The operator also takes over as soon as the robot has, this many steps in a row, moved against the
    # expert's direction or held the gripper the other way (`DriftWatch`). None: only `takeover_after`.
    takeover_drift: Annotated[int, Field(ge=1, le=99)] | None = None

    def __post_init__(self) -> None:
        unknown = sorted(set(self.tasks) - set(TASKS))
        if unknown or not self.tasks:
            raise ValueError(f"tasks must be some of {list(TASKS)}, got {list(self.tasks)}")
        bad = sorted(set(self.methods) - set(METHODS))
        if bad:
            raise ValueError(f"methods must be some of {list(METHODS)}, got {bad}")
        for model, settings in self.variants.items():
            method, at, name = model.partition("@")
            if not at or method not in METHODS or not VARIANT_NAME.fullmatch(name):
                raise ValueError(
                    f"a variant is METHOD@NAME with METHOD one of {list(METHODS)} and NAME of letters, "
                    f"digits and _ (up to 40), got {model!r}"
                )
            if not settings:
                raise ValueError(f"variant {model!r} changes no setting")
        if self.variants and self.sweep is not None:
            raise ValueError("variants extend the methods, not a sweep: give one of --variant, --sweep")
        unknown_steer = sorted(set(self.steer) - {BASE, *self.adapted_models})
        if unknown_steer:
            raise ValueError(f"steer names models not in this run: {unknown_steer}")
        if self.online_cycles and BASE in self.steer:
            raise ValueError("the online loop's round 0 is the base: steer its methods (naive, full)")
        bad_steering = sorted(set(self.steering) - set(STEERING_SETTINGS))
        if bad_steering:
            raise ValueError(
                f"steering settings must be some of {list(STEERING_SETTINGS)}, got {bad_steering}"
            )
        if self.online_cycles and self.sweep is not None:
            raise ValueError("the online loop runs the methods, not a sweep: give one of --online, --sweep")
        if (self.online_cycles + 1) * self.counts.attempts_per_task > CANARY_ATTEMPT_BASE:
            raise ValueError(
                f"(online_cycles + 1) * attempts_per_task must be <= {CANARY_ATTEMPT_BASE} (attempt layouts)"
            )
        if self.online_cycles and self.counts.attempts_per_task < 1:
            raise ValueError("the online loop needs attempts_per_task >= 1")

    @property
    def operator(self) -> bool:
        """Whether an operator watches the site's stored attempts."""
        return self.takeover_after is not None or self.takeover_drift is not None

    @property
    def models(self) -> tuple[str, ...]:
        """Everything evaluated: the base policy, one adapted model per method or sweep value, then the
        steered ones."""
        return (BASE, *self.adapted_models, *(steered(model) for model in self.steer))

    @property
    def adapted_models(self) -> tuple[str, ...]:
        if self.sweep is None:
            return (*self.methods, *self.variants)
        return tuple(sweep_model(self.sweep, value) for value in SWEEP_VALUES[self.sweep])

    def adaptation_of(self, model: str) -> tuple[str, dict[str, Any]]:
        """(method, overrides) of an adapted model."""
        if model in self.variants:
            return model.partition("@")[0], {**self.overrides, **self.variants[model]}
        if "=" in model:
            name, value = model.split("=", 1)
            number = float(value)
            typed: float | int = int(number) if name == "k" else number
            return "full", {**self.overrides, SWEEP_OVERRIDE[name]: typed}
        return model, dict(self.overrides)

    def eval_splits(self, model: str) -> tuple[Split, ...]:
        """Sweeps measure in-distribution and OOD only (the paper's sensitivity table)."""
        return ("in_distribution", "ood") if self.sweep is not None and unsteered(model) != BASE else SPLITS

    def eval_count(self, split: Split) -> int:
        return {
            "in_distribution": self.counts.eval_in_distribution,
            "ood": self.counts.eval_ood,
            "source": self.counts.eval_source,
        }[split]

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["tasks"] = list(self.tasks)
        data["methods"] = list(self.methods)
        return data

    def fingerprint(self) -> str:
        """Identifies what the recorded units mean: a resumed run must have the same one."""
        data = self.to_dict()
        data.pop("adaptation_timeout_s")
        data.pop("videos")
        data.pop("keep_rollouts")
        for name in ("takeover_after", "takeover_drift"):
            if data[name] is None:  # runs from before operators existed keep their fingerprint
                data.pop(name)
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


STEERING_SETTINGS = ("weight", "k", "min_similarity", "sigma_bins", "agreement", "window", "threshold")


def steered(model: str) -> str:
    return model + STEERED


def unsteered(model: str) -> str:
    """The model a steered arm steers (`full+steer` -> `full`); any other model is its own."""
    return model.removesuffix(STEERED)


def sweep_model(sweep: str, value: float) -> str:
    return f"{sweep}={value:g}"


def domain_of(task: str, split: Split) -> str:
    if split == "in_distribution":
        return TARGET_DOMAIN
    if split == "ood":
        return OOD_DOMAIN[task]
    return SOURCE_DOMAIN


def preset(name: Literal["quick", "full"], **changes: Any) -> ExperimentConfig:
    if name not in ("quick", "full"):
        raise ValueError(f"preset must be 'quick' or 'full', got {name!r}")
    values: dict[str, Any] = (
        {"counts": QUICK_COUNTS, "seeds": 1, "videos": 1} if name == "quick" else {"counts": FULL_COUNTS}
    )
    values.update(changes)
    return ExperimentConfig(preset=name, **values)
