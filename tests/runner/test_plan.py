"""The seed plan, the ledger and the experiment configuration."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest

from expres.clients.runner.config import (
    FULL_COUNTS,
    METHODS,
    OOD_DOMAIN,
    QUICK_COUNTS,
    SPLITS,
    TASKS,
    ExperimentConfig,
    domain_of,
    preset,
)
from expres.clients.runner.ledger import Ledger
from expres.clients.runner.seeds import MAX_EXPERIMENT_SEEDS, SeedPlan, demo_assignment


def _all_seeds(seeds: int, counts=FULL_COUNTS, per: int = 50) -> dict[str, set[int]]:
    """Every env seed of a run with `seeds` experiment seeds, grouped by purpose (`per` episodes each,
    beyond any preset's counts)."""
    groups: dict[str, set[int]] = {
        "source_demo": set(),
        "target_demo": set(),
        "attempt": set(),
        "probe": set(),
        "eval": set(),
    }
    for experiment_seed in range(seeds):
        plan = SeedPlan(experiment_seed)
        for task_index, episode in itertools.product(range(len(TASKS)), range(per)):
            groups["source_demo"].add(plan.source_demo(task_index, episode))
            groups["target_demo"].add(plan.target_demo(task_index, episode))
            groups["attempt"].add(plan.attempt(task_index, episode))
            groups["probe"].add(plan.probe(task_index, episode))
            for split in SPLITS:
                groups["eval"].add(plan.evaluation(split, task_index, episode))
    return groups


def test_evaluation_seeds_never_overlap_data_seeds() -> None:
    groups = _all_seeds(MAX_EXPERIMENT_SEEDS)
    data = groups["source_demo"] | groups["target_demo"] | groups["attempt"] | groups["probe"]
    assert not groups["eval"] & data
    for a, b in itertools.combinations(groups, 2):
        assert not groups[a] & groups[b], (a, b)


def test_every_episode_of_a_run_has_its_own_seed() -> None:
    plan_seeds = []
    for experiment_seed in range(5):
        plan = SeedPlan(experiment_seed)
        for task_index, episode in itertools.product(range(len(TASKS)), range(30)):
            plan_seeds += [plan.target_demo(task_index, episode), plan.attempt(task_index, episode)]
            plan_seeds += [plan.evaluation(s, task_index, episode) for s in SPLITS]
    assert len(plan_seeds) == len(set(plan_seeds))


def test_models_of_one_seed_share_evaluation_layouts_and_seeds_differ() -> None:
    assert SeedPlan(0).evaluation("ood", 2, 3) == SeedPlan(0).evaluation("ood", 2, 3)
    assert SeedPlan(0).evaluation("ood", 2, 3) != SeedPlan(1).evaluation("ood", 2, 3)
    # the memory's prior tasks are the same for every experiment seed
    assert SeedPlan(0).source_demo(1, 0) == SeedPlan(4).source_demo(1, 0)


@pytest.mark.parametrize(
    ("args", "match"), [((MAX_EXPERIMENT_SEEDS,), "experiment seed"), ((-1,), "experiment seed")]
)
def test_seed_plan_refuses_out_of_range_experiment_seeds(args: tuple[int], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SeedPlan(*args)


def test_seed_plan_refuses_indices_that_would_collide() -> None:
    with pytest.raises(ValueError, match="episode index"):
        SeedPlan(0).attempt(0, 1000)
    with pytest.raises(ValueError, match="split"):
        SeedPlan(0).seed("eval", 0, 0)


def test_seeds_follow_the_documented_formula() -> None:
    """seed = OFFSET + experiment_seed * 10_000 + task_index * 1_000 + i, eval + split_index * 100_000
    (the module docstring), as integers; the shared source memory has no experiment-seed block."""
    plan = SeedPlan(3)
    seeds = {
        "source_demo": plan.source_demo(2, 7),
        "target_demo": plan.target_demo(2, 7),
        "attempt": plan.attempt(9, 999),
        "probe": plan.probe(0, 0),
        **{split: plan.evaluation(split, 1, 5) for split in SPLITS},
    }
    assert seeds == {
        "source_demo": 1_002_007,
        "target_demo": 2_032_007,
        "attempt": 3_039_999,
        "probe": 4_030_000,
        "in_distribution": 5_031_005,
        "ood": 5_131_005,
        "source": 5_231_005,
    }
    assert all(type(seed) is int for seed in seeds.values())
    with pytest.raises(ValueError, match=r"task index must be in \[0, 10\), got 10"):
        plan.attempt(10, 0)
    with pytest.raises(ValueError, match="^a split is given for evaluation seeds and only for them$"):
        plan.seed("attempt", 0, 0, "ood")


def test_the_validation_plan_moves_every_purpose_but_the_shared_source_memory() -> None:
    evaluation, validation = SeedPlan(1), SeedPlan(1, "validation")
    assert validation.source_demo(2, 3) == evaluation.source_demo(2, 3)
    for purpose in ("target_demo", "attempt", "probe"):
        assert getattr(validation, purpose)(2, 3) == getattr(evaluation, purpose)(2, 3) + 10_000_000
    assert validation.evaluation("ood", 2, 3) == evaluation.evaluation("ood", 2, 3) + 10_000_000
    with pytest.raises(ValueError, match="seed plan must be 'evaluation' or 'validation', got 'tuning'"):
        SeedPlan(0, "tuning")  # type: ignore[arg-type]


def test_twelve_demonstrations_cover_the_five_tasks() -> None:
    plan = demo_assignment(12, 5)
    per_task = [sum(1 for t, _ in plan if t == task) for task in range(5)]
    assert per_task == [3, 3, 2, 2, 2]
    assert len(set(plan)) == 12
    assert demo_assignment(7, 3) == [(0, 0), (1, 0), (2, 0), (0, 1), (1, 1), (2, 1), (0, 2)]


def test_presets_and_pairing() -> None:
    quick = preset("quick")
    assert quick.seeds == 1 and quick.counts == QUICK_COUNTS and quick.preset == "quick"
    assert preset("quick", seeds=2).seeds == 2
    assert preset("full").seeds == 3 and preset("full", seeds=5).seeds == 5
    assert quick.models == ("base", *METHODS)
    assert domain_of("stack_bowls", "ood") == "ood_objects" == OOD_DOMAIN["stack_bowls"]
    assert domain_of("stack_bowls", "in_distribution") == "target"
    assert domain_of("stack_bowls", "source") == "source"


def test_sweep_models_map_to_full_with_the_override() -> None:
    config = preset("quick", sweep="beta", overrides={"epochs": 1})
    assert config.adapted_models == ("beta=0.5", "beta=0.75", "beta=1", "beta=1.25", "beta=1.5")
    assert config.adaptation_of("beta=0.75") == ("full", {"epochs": 1, "threshold": 0.75})
    k_config = preset("quick", sweep="k")
    method, overrides = k_config.adaptation_of("k=7")
    assert method == "full" and overrides == {"k": 7} and isinstance(overrides["k"], int)
    assert config.eval_splits("beta=1") == ("in_distribution", "ood")
    assert config.eval_splits("base") == SPLITS


def test_variants_are_methods_with_overrides_of_their_own() -> None:
    config = preset("quick", overrides={"steps": 10}, variants={"full@d3": {"demo_weight": 3, "steps": 20}})
    assert config.adapted_models == (*config.methods, "full@d3")
    assert config.adaptation_of("full@d3") == ("full", {"steps": 20, "demo_weight": 3})
    assert config.adaptation_of("full") == ("full", {"steps": 10})
    assert preset("quick", variants={"full@a": {"k": 1}}).fingerprint() != config.fingerprint()


@pytest.mark.parametrize(
    ("variants", "match"),
    [
        ({"full": {"k": 1}}, "METHOD@NAME"),
        ({"magic@x": {"k": 1}}, "METHOD@NAME"),
        ({"full@a b": {"k": 1}}, "METHOD@NAME"),
        ({"full@x": {}}, "changes no setting"),
    ],
)
def test_config_refuses_bad_variants(variants: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ExperimentConfig(variants=variants)
    with pytest.raises(ValueError, match="not a sweep"):
        ExperimentConfig(variants={"full@x": {"k": 1}}, sweep="beta")


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"tasks": ("fly",)}, "tasks"),
        ({"methods": ("magic",)}, "methods"),
        ({"seeds": 0}, "seeds"),
        ({"sweep": "lr"}, "sweep"),
        ({"replan_every": 0}, "replan_every"),
        ({"replan_every": "sometimes"}, "replan_every"),
        ({"replan_every": None}, "replan_every"),
    ],
)
def test_config_refuses_bad_values(changes: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ExperimentConfig(**changes)


def test_fingerprint_ignores_presentation_but_not_protocol() -> None:
    base = preset("quick")
    assert base.fingerprint() == preset("quick", videos=5).fingerprint()
    assert base.fingerprint() != preset("quick", replan_every=3).fingerprint()


def test_ledger_resumes_done_units_and_reports_interrupted_ones(tmp_path: Path) -> None:
    path = tmp_path / "units.jsonl"
    with Ledger(path) as ledger:
        ledger.start("a", episode_id="ep-a")
        ledger.finish("a", {"success": True})
        ledger.start("b", episode_id="ep-b")
    with path.open("a") as handle:
        handle.write('{"key": "c", "state": "do')  # torn last line
    with Ledger(path) as resumed:
        assert "a" in resumed and resumed.get("a") == {"success": True}
        assert "b" not in resumed and resumed.interrupted("b") == {"episode_id": "ep-b"}
        assert resumed.interrupted("a") is None
        assert "c" not in resumed
        resumed.finish("b", {"success": False})
        assert [key for key, _ in resumed.items()] == ["a", "b"]
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]
    assert lines[-1] == {"key": "b", "state": "done", "data": {"success": False}}


def test_the_cli_reads_variants_and_their_settings() -> None:
    from expres.clients.cli import build_parser
    from expres.clients.runner.cli import config_from_args

    args = build_parser().parse_args(
        ["experiment", "--quick", "--variant", "full@d3", "demo_weight=3", 'target_modules=["q_proj"]']
        + ["--variant", "naive@w2", "demo_weight=2"]
    )
    config = config_from_args(args)
    assert config.variants == {
        "full@d3": {"demo_weight": 3, "target_modules": ["q_proj"]},
        "naive@w2": {"demo_weight": 2},
    }


@pytest.mark.parametrize(
    ("flag", "expected"),
    [([], "server"), (["--replan-every", "3"], 3), (["--replan-every", "ensemble"], "ensemble")],
)
def test_the_runtime_replans_as_the_server_says_unless_told(flag: list[str], expected: object) -> None:
    from expres.clients.cli import build_parser
    from expres.clients.runner.cli import config_from_args

    config = config_from_args(build_parser().parse_args(["experiment", "--quick", *flag]))
    assert config.replan_every == expected


def test_a_variant_is_labelled_as_its_method_and_name() -> None:
    from expres.clients.runner.labels import label

    assert label("full@d3") == "ExpReS (full) @d3"
    assert label("full@d3+steer") == "ExpReS (full) @d3 + steering"


@pytest.mark.parametrize("value", ["client", "0"])
def test_an_unknown_horizon_is_refused_naming_replan_every(value: str) -> None:
    from expres.clients.cli import build_parser
    from expres.clients.runner.cli import config_from_args

    with pytest.raises(ValueError, match="replan_every"):
        config_from_args(build_parser().parse_args(["experiment", "--quick", "--replan-every", value]))
