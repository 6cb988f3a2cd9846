"""The seed plan: which env seed each episode of a run uses, in disjoint ranges by purpose.

Evaluation layouts are never seen as demonstrations or adaptation data: every purpose owns its own
block of seeds, and within a block the seed index of the experiment (0..seeds-1) and the task select
a sub-block. All models of one experiment seed are evaluated on the same layouts (paired comparison).

    purpose          seed = OFFSET + experiment_seed * SEED_STRIDE + task_index * TASK_STRIDE + i
    source_demo      1_000_000   (step 0: prior-task memory, shared by every experiment seed)
    target_demo      2_000_000   (step 2: expert demonstrations)
    attempt          3_000_000   (step 2: the base robot's own tries, stored as outcomes)
    probe            4_000_000   (retrieval-quality probes, stored briefly, then deleted)
    eval             5_000_000 + split_index * SPLIT_STRIDE   (steps 1 and 3)

The `validation` plan (for tuning adaptation presets) shifts every purpose but source_demo by
VALIDATION_OFFSET: its demonstrations, attempts and evaluation layouts are disjoint from the reported
`evaluation` plan's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from expres.clients.runner.config import SPLITS, SeedPlanName, Split

Purpose = Literal["source_demo", "target_demo", "attempt", "probe", "eval"]
OFFSETS: dict[Purpose, int] = {
    "source_demo": 1_000_000,
    "target_demo": 2_000_000,
    "attempt": 3_000_000,
    "probe": 4_000_000,
    "eval": 5_000_000,
}
# The validation plan (tuning presets) adds this to every purpose but the shared source memory, so no
# layout a reported table is evaluated on, demonstrated or attempted was ever seen while tuning.
VALIDATION_OFFSET = 10_000_000
SEED_STRIDE = 10_000  # experiment seeds
TASK_STRIDE = 1_000  # tasks within an experiment seed; also the most episodes per (purpose, task)
SPLIT_STRIDE = 100_000  # evaluation splits; keeps 10 experiment seeds apart
MAX_EXPERIMENT_SEEDS = SPLIT_STRIDE // SEED_STRIDE


@dataclass(frozen=True)
class SeedPlan:
    experiment_seed: int
    plan: SeedPlanName = "evaluation"

    def __post_init__(self) -> None:
        if self.plan not in ("evaluation", "validation"):
            raise ValueError(f"seed plan must be 'evaluation' or 'validation', got {self.plan!r}")
        if not 0 <= self.experiment_seed < MAX_EXPERIMENT_SEEDS:
            raise ValueError(
                f"experiment seed must be in [0, {MAX_EXPERIMENT_SEEDS}), got {self.experiment_seed}"
            )

    def seed(self, purpose: Purpose, task_index: int, episode: int, split: Split | None = None) -> int:
        if not 0 <= episode < TASK_STRIDE:
            raise ValueError(f"episode index must be in [0, {TASK_STRIDE}), got {episode}")
        if not 0 <= task_index < SEED_STRIDE // TASK_STRIDE:
            raise ValueError(f"task index must be in [0, {SEED_STRIDE // TASK_STRIDE}), got {task_index}")
        if (purpose == "eval") != (split is not None):
            raise ValueError("a split is given for evaluation seeds and only for them")
        base = OFFSETS[purpose]
        if split is not None:
            base += SPLITS.index(split) * SPLIT_STRIDE
        # The memory's prior tasks are seeded once per run, so their seeds do not depend on the seed.
        block = 0 if purpose == "source_demo" else self.experiment_seed
        if self.plan == "validation" and purpose != "source_demo":
            base += VALIDATION_OFFSET
        return base + block * SEED_STRIDE + task_index * TASK_STRIDE + episode

    def source_demo(self, task_index: int, episode: int) -> int:
        return self.seed("source_demo", task_index, episode)

    def target_demo(self, task_index: int, episode: int) -> int:
        return self.seed("target_demo", task_index, episode)

    def attempt(self, task_index: int, episode: int) -> int:
        return self.seed("attempt", task_index, episode)

    def probe(self, task_index: int, episode: int) -> int:
        return self.seed("probe", task_index, episode)

    def evaluation(self, split: Split, task_index: int, episode: int) -> int:
        return self.seed("eval", task_index, episode, split)


def demo_assignment(n_demos: int, n_tasks: int) -> list[tuple[int, int]]:
    """(task_index, episode) of each of `n_demos` demonstrations, round-robin over the tasks
    (12 over 5 tasks: 3, 3, 2, 2, 2), so that every task gets at least one when there are enough."""
    counters = [0] * n_tasks
    plan = []
    for index in range(n_demos):
        task = index % n_tasks
        plan.append((task, counters[task]))
        counters[task] += 1
    return plan
