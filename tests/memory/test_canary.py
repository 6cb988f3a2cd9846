"""The canary rule: the exact posterior probability, and the operating characteristics of the defaults
by simulation of the exact rule (looks after every outcome), which docs/adaptation.md tabulates."""

from __future__ import annotations

import numpy as np
import pytest

from expres.schemas.jobs import CanaryRule
from expres.services.memory.canary import decide, operating_characteristics, probability_better


@pytest.mark.parametrize("candidate,incumbent", [((10, 20), (7, 20)), ((3, 25), (9, 22)), ((0, 5), (5, 5))])
def test_the_posterior_probability_matches_sampling(candidate, incumbent):
    rng = np.random.default_rng(0)
    c = rng.beta(1 + candidate[0], 1 + candidate[1] - candidate[0], 400_000)
    i = rng.beta(1 + incumbent[0], 1 + incumbent[1] - incumbent[0], 400_000)
    assert probability_better(candidate, incumbent) == pytest.approx(float((c >= i).mean()), abs=0.005)
    assert probability_better((4, 10), (4, 10)) == pytest.approx(0.5)


def test_the_rule_waits_for_both_arms_then_decides():
    rule = CanaryRule(min_episodes=20, max_episodes=60)
    assert decide(rule, (20, 20), (0, 19)) == "running"  # the incumbent arm is short
    assert decide(rule, (18, 20), (8, 20)) == "promoted"
    assert decide(rule, (5, 20), (15, 20)) == "rolled_back"
    assert decide(rule, (10, 20), (10, 20)) == "running"
    assert decide(rule, (30, 60), (30, 60)) == "kept_incumbent"


def test_at_the_cap_the_leader_rule_lets_the_arm_ahead_serve():
    leader = CanaryRule(min_episodes=20, max_episodes=60, at_cap="leader")
    assert decide(leader, (27, 60), (25, 60)) == "promoted"  # ahead, undecided by promote_at
    assert decide(leader, (30, 60), (30, 60)) == "kept_incumbent"  # a tie keeps the incumbent
    assert decide(leader, (25, 60), (27, 60)) == "kept_incumbent"
    assert decide(leader, (27, 59), (25, 59)) == "running"  # before the cap it is the default rule
    assert decide(CanaryRule(), (27, 60), (25, 60)) == "kept_incumbent"


@pytest.mark.slow
def test_the_defaults_rarely_promote_a_worse_candidate_and_usually_promote_a_clearly_better_one():
    rule = CanaryRule()  # what every site gets
    equal = operating_characteristics(rule, 0.47, 0.47, 400, seed=1)
    worse = operating_characteristics(rule, 0.40, 0.47, 400, seed=2)
    much_worse = operating_characteristics(rule, 0.30, 0.47, 400, seed=3)
    better = operating_characteristics(rule, 0.62, 0.47, 400, seed=4)
    assert equal.promoted <= 0.22  # 16% in the docs' 600-run table
    assert worse.promoted <= 0.10 and much_worse.promoted <= 0.03
    assert much_worse.rolled_back >= 0.8
    assert better.promoted >= 0.55
    assert 20 <= better.mean_episodes_per_arm <= 60
