"""The canary rule: when the outcomes of a candidate's and an incumbent's episodes decide between them.

Each arm's success rate has a Beta(1 + successes, 1 + failures) posterior (a uniform prior). After every
counted outcome, once both arms hold `min_episodes`, the rule looks at P(candidate >= incumbent):
promote at `promote_at` or above, roll back at `rollback_at` or below, and when both arms reach
`max_episodes` undecided, keep the incumbent (a candidate must prove itself), or with `at_cap`
"leader" let the arm ahead serve. Looking after every
outcome inflates the error rates of a single test; `operating_characteristics` simulates the exact rule
so that the defaults are chosen from what it does (docs/adaptation.md, tests/memory/test_canary.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from expres.schemas.jobs import CanaryDecision, CanaryRule


def _log_beta(a: float, b: float) -> float:
    return math.lgamma(a) + math.lgamma(b) - math.lgamma(a + b)


def probability_better(candidate: tuple[int, int], incumbent: tuple[int, int]) -> float:
    """P(p_c >= p_i) for p_c ~ Beta(1 + s_c, 1 + f_c), p_i ~ Beta(1 + s_i, 1 + f_i); arms as
    (successes, episodes). Exact for integer parameters (a finite sum over the candidate's alpha)."""
    a_c, b_c = 1 + candidate[0], 1 + candidate[1] - candidate[0]
    a_i, b_i = 1 + incumbent[0], 1 + incumbent[1] - incumbent[0]
    if min(b_c, b_i, a_c, a_i) < 1:
        raise ValueError("successes must lie between 0 and episodes")
    total = 0.0
    base = _log_beta(a_i, b_i)
    for k in range(a_c):
        total += math.exp(_log_beta(a_i + k, b_i + b_c) - math.log(b_c + k) - _log_beta(1 + k, b_c) - base)
    return min(1.0, max(0.0, total))


def decide(rule: CanaryRule, candidate: tuple[int, int], incumbent: tuple[int, int]) -> CanaryDecision:
    """The decision after the latest outcome; arms as (successes, episodes)."""
    if min(candidate[1], incumbent[1]) < rule.min_episodes:
        return "running"
    p = probability_better(candidate, incumbent)
    if p >= rule.promote_at:
        return "promoted"
    if p <= rule.rollback_at:
        return "rolled_back"
    if min(candidate[1], incumbent[1]) >= rule.max_episodes:
        return "promoted" if rule.at_cap == "leader" and p > 0.5 else "kept_incumbent"
    return "running"


@dataclass(frozen=True)
class Characteristics:
    candidate_rate: float
    incumbent_rate: float
    promoted: float  # share of simulated canaries that promoted the candidate
    rolled_back: float
    kept: float
    mean_episodes_per_arm: float


def operating_characteristics(
    rule: CanaryRule, candidate_rate: float, incumbent_rate: float, runs: int, seed: int = 0
) -> Characteristics:
    """Simulates `runs` canaries of the exact rule: episodes alternate between the arms (what a
    share of 0.5 gives on average), the rule looks after every outcome."""
    rng = np.random.default_rng(seed)
    counts = {"promoted": 0, "rolled_back": 0, "kept_incumbent": 0}
    episodes = 0
    for _ in range(runs):
        c = i = n = 0
        decision: CanaryDecision = "running"
        while decision == "running":
            n += 1
            c += int(rng.random() < candidate_rate)
            decision = decide(rule, (c, n), (i, n - 1)) if n - 1 >= 1 else "running"
            if decision != "running":
                break
            i += int(rng.random() < incumbent_rate)
            decision = decide(rule, (c, n), (i, n))
        counts[decision] += 1
        episodes += n
    return Characteristics(
        candidate_rate,
        incumbent_rate,
        counts["promoted"] / runs,
        counts["rolled_back"] / runs,
        counts["kept_incumbent"] / runs,
        episodes / runs,
    )
