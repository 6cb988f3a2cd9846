"""Adapters per site in the registry: each site's active adapter, deactivation of one site or all,
canaries decided by counted outcomes (and by hand), and jobs that belong to one site. Both backends."""

from __future__ import annotations

import pytest

from expres.schemas.jobs import AdapterMetadata, CanaryOutcome, CanaryRule
from expres.services.common.exceptions import ConflictError, InvalidInputError, NotFoundError
from expres.services.memory.adapter_registry import AdapterRegistry
from tests.support.memory import peft_files

RULE = CanaryRule(min_episodes=5, max_episodes=12)


@pytest.fixture
def registry(tmp_path, make_engine) -> AdapterRegistry:
    return AdapterRegistry(make_engine("db.sqlite3"), tmp_path / "adapters")


def publish(registry: AdapterRegistry, site: str) -> str:
    metadata = AdapterMetadata(site=site, base_checkpoint_id="base-v1", encoder_id="enc")
    return registry.create(metadata, peft_files()).id


def outcomes(
    registry: AdapterRegistry, site: str, adapter_id: str | None, successes: int, failures: int, tag: str
):
    last = None
    for i in range(successes + failures):
        outcome = CanaryOutcome(
            site=site, episode_id=f"{tag}-{i}", adapter_id=adapter_id, success=i < successes
        )
        last = registry.record_outcome(outcome)
    return last


def test_each_site_has_its_own_active_adapter_and_deactivation_is_per_site(registry):
    kitchen, lab = publish(registry, "kitchen"), publish(registry, "lab")
    registry.activate(kitchen)
    registry.activate(lab)
    assert registry.active("kitchen").adapter.id == kitchen and registry.active("lab").adapter.id == lab
    newer = publish(registry, "kitchen")
    registry.activate(newer)  # replaces only the kitchen's
    assert registry.active("kitchen").adapter.id == newer and registry.active("lab").adapter.id == lab
    assert {s.site: s.adapter.id for s in registry.site_map().sites} == {"kitchen": newer, "lab": lab}
    assert registry.deactivate("kitchen").adapter is None
    assert registry.active("lab").adapter.id == lab
    registry.activate(newer)
    registry.deactivate()  # every site
    assert registry.site_map().sites == []
    assert registry.get(kitchen).site == "kitchen" and not registry.get(lab).active


def test_an_adapter_serving_a_site_or_in_a_canary_cannot_be_deleted(registry):
    active, candidate = publish(registry, "kitchen"), publish(registry, "kitchen")
    registry.activate(active)
    registry.start_canary(candidate, RULE)
    with pytest.raises(ConflictError, match="active at site 'kitchen'"):
        registry.delete(active)
    with pytest.raises(ConflictError, match="canary of site 'kitchen'"):
        registry.delete(candidate)
    assert registry.get(candidate).canary and not registry.get(candidate).active


def test_a_better_candidate_is_promoted_by_its_outcomes(registry):
    incumbent, candidate = publish(registry, "kitchen"), publish(registry, "kitchen")
    registry.activate(incumbent)
    started = registry.start_canary(candidate, RULE)
    assert started.canary.incumbent.adapter_id == incumbent and started.canary.decision == "running"
    outcomes(registry, "kitchen", incumbent, 1, 4, "i")
    site = outcomes(registry, "kitchen", candidate, 4, 0, "c")
    assert site.canary is not None and site.canary.candidate.episodes == 4  # below min_episodes
    site = outcomes(registry, "kitchen", candidate, 1, 0, "c-last")
    assert site.canary is None and site.last_canary.decision == "promoted"
    assert (
        site.last_canary.candidate.successes == 5 and site.last_canary.p_candidate_better >= RULE.promote_at
    )
    assert registry.active("kitchen").adapter.id == candidate


def test_a_worse_candidate_is_rolled_back_and_an_undecided_one_keeps_the_incumbent(registry):
    candidate = publish(registry, "kitchen")  # against the base: no active adapter at the site
    registry.start_canary(candidate, RULE)
    outcomes(registry, "kitchen", None, 5, 0, "base")
    site = outcomes(registry, "kitchen", candidate, 0, 5, "cand")
    assert site.last_canary.decision == "rolled_back" and registry.active("kitchen").adapter is None
    again = publish(registry, "kitchen")
    registry.start_canary(again, RULE)
    for i in range(RULE.max_episodes):  # equal arms: never decisive, the incumbent stays at the cap
        outcomes(registry, "kitchen", None, int(i % 2 == 0), int(i % 2 == 1), f"b{i}")
        site = outcomes(registry, "kitchen", again, int(i % 2 == 0), int(i % 2 == 1), f"a{i}")
    assert site.last_canary.decision == "kept_incumbent" and registry.active("kitchen").adapter is None


def test_outcomes_count_once_per_episode_and_only_for_the_arms(registry):
    candidate = publish(registry, "kitchen")
    registry.start_canary(candidate, RULE)
    outcome = CanaryOutcome(site="kitchen", episode_id="ep-1", adapter_id=candidate, success=True)
    registry.record_outcome(outcome)
    site = registry.record_outcome(outcome)  # a retried report
    assert site.canary.candidate.episodes == 1
    other = CanaryOutcome(site="kitchen", episode_id="ep-2", adapter_id="someone-else", success=True)
    assert registry.record_outcome(other).canary.incumbent.episodes == 0
    nowhere = CanaryOutcome(site="lab", episode_id="ep-3", adapter_id=None, success=True)
    assert registry.record_outcome(nowhere).canary is None  # no canary there: nothing to count


def test_an_operator_promotes_or_rolls_back_by_hand_and_activation_ends_a_canary(registry):
    incumbent, candidate = publish(registry, "kitchen"), publish(registry, "kitchen")
    registry.activate(incumbent)
    registry.start_canary(candidate, RULE)
    assert registry.decide_by_hand("kitchen", "rolled_back").last_canary.decision == "rolled_back"
    assert registry.active("kitchen").adapter.id == incumbent
    with pytest.raises(NotFoundError, match="no running canary"):
        registry.decide_by_hand("kitchen", "promoted")
    registry.start_canary(candidate, RULE)
    assert registry.decide_by_hand("kitchen", "promoted").adapter.id == candidate
    third = publish(registry, "kitchen")
    registry.start_canary(third, RULE)
    registry.activate(candidate)  # activating something else stops the canary
    assert registry.site_map().sites[0].last_canary.decision == "stopped"
    with pytest.raises(ConflictError, match="already the active adapter"):
        registry.start_canary(candidate, RULE)
    with pytest.raises(InvalidInputError, match="max_episodes"):
        registry.start_canary(third, CanaryRule(min_episodes=10, max_episodes=5))


def test_the_site_map_survives_a_restart(tmp_path, make_engine):
    registry = AdapterRegistry(make_engine("db.sqlite3"), tmp_path / "adapters")
    active, candidate = publish(registry, "kitchen"), publish(registry, "kitchen")
    registry.activate(active)
    registry.start_canary(candidate, RULE)
    outcomes(registry, "kitchen", candidate, 2, 0, "c")
    restarted = AdapterRegistry(make_engine("db.sqlite3"), tmp_path / "adapters")
    (site,) = restarted.site_map().sites
    assert site.adapter.id == active and site.canary.candidate.successes == 2
