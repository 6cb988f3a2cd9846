"""The experiment's orchestration with in-memory stand-ins for the two service clients and the episodes
(the runtime and the report writer have their own tests; the live path is test_experiment_e2e)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from expres.clients.runner import experiment as experiment_module
from expres.clients.runner.config import SPLITS, EpisodeCounts, preset
from expres.clients.runner.experiment import Experiment, ExperimentError
from expres.clients.runner.ledger import Ledger
from expres.clients.runner.rollouts import DemoResult
from expres.clients.runner.seeds import SeedPlan
from expres.clients.runtime import EpisodeRecord

COUNTS = EpisodeCounts(
    source_demos_per_task=1,
    target_demos=3,
    attempts_per_task=1,
    eval_in_distribution=2,
    eval_ood=1,
    eval_source=1,
    retrieval_probes_per_task=1,
)


@dataclass
class FakeInference:
    active: str | None = None
    jobs: list[dict[str, Any]] = field(default_factory=list)
    activations: list[str | None] = field(default_factory=list)
    fires: bool = True
    refuse: set[str] = field(default_factory=set)  # job ids whose gate refuses
    worse: set[str] = field(default_factory=set)  # adapter ids their canary rolls back
    canary: dict[str, Any] | None = None  # the running canary of `target`
    canary_episodes: int = 3  # stored outcomes a canary needs to decide
    decisions: list[tuple[str, str]] = field(default_factory=list)

    def count_outcome(self) -> None:
        """What the memory's rule does, in miniature: after enough outcomes, decide."""
        if self.canary is None:
            return
        self.canary["remaining"] -= 1
        if self.canary["remaining"] > 0:
            return
        candidate = self.canary["candidate"]
        decision = "rolled_back" if candidate in self.worse else "promoted"
        if decision == "promoted":
            self.active = candidate
        self.decisions.append((candidate, decision))
        self.canary = None

    def site_map(self) -> Any:
        arm = SimpleNamespace(model_dump=lambda: {"episodes": 2, "successes": 1})
        last = None
        if self.decisions:
            last = SimpleNamespace(
                decision=self.decisions[-1][1], candidate=arm, incumbent=arm, p_candidate_better=0.5
            )
        adapter = None if self.active is None else SimpleNamespace(id=self.active)
        site = SimpleNamespace(site="target", adapter=adapter, canary=self.canary, last_canary=last)
        return SimpleNamespace(sites=[site])

    def adaptation_trigger(self) -> Any:
        return SimpleNamespace(fires=self.fires, success_rate=0.5)

    def deactivate_adapter(self) -> None:
        self.active = None
        self.activations.append(None)

    def activate_adapter(self, adapter_id: str) -> None:
        self.active = adapter_id
        self.activations.append(adapter_id)

    def start_canary(self, adapter_id: str) -> None:
        self.canary = {"candidate": adapter_id, "incumbent": self.active, "remaining": self.canary_episodes}

    def create_adaptation(self, **fields: Any) -> Any:
        self.jobs.append(fields)
        return SimpleNamespace(id=f"job-{len(self.jobs)}")

    def wait_for_adaptation(self, job_id: str, timeout: float) -> Any:
        number = job_id.split("-")[1]
        return SimpleNamespace(
            id=job_id,
            state="succeeded",
            adapter_id=f"adapter-{number}",
            error=None,
            metrics={"wall_time_s": 3.0, "triplet_fraction": 0.75, "losses": [1, 2]},
            gate={"passed": job_id not in self.refuse},
        )


@dataclass
class FakeMemory:
    inference: Any = None
    episodes: dict[str, int] = field(default_factory=dict)  # episode id -> experiences
    deleted: list[str] = field(default_factory=list)
    cycle: int = 0

    def advance_cycle(self) -> Any:
        self.cycle += 1
        return SimpleNamespace(cycle=self.cycle)

    def stats(self) -> Any:
        buffers = {
            "success": SimpleNamespace(count=1, capacity=10_000),
            "failure": SimpleNamespace(count=0, capacity=10_000),
        }
        return SimpleNamespace(
            total=sum(self.episodes.values()),
            archived=0,
            cycle=self.cycle,
            buffers=buffers,
            bytes_per_experience=4400.0,
            raw_bytes_per_experience=150_000.0,
            compression_ratio=34.0,
            embedding_compression_ratio=36.75,
            embedding_dim=1024,
            embedding_dtype="float32",
            encoder_id="enc",
        )

    def delete_episode(self, episode_id: str) -> Any:
        """As the memory answers: an episode with nothing stored is a 404."""
        from expres.clients.sdk import NotFound

        self.deleted.append(episode_id)
        if episode_id not in self.episodes:
            raise NotFound(status_code=404, detail=f"episode {episode_id!r} has no experiences")
        return SimpleNamespace(deleted=self.episodes.pop(episode_id))

    def site_map(self) -> Any:
        return self.inference.site_map()


@pytest.fixture
def fakes(monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    inference, memory = FakeInference(), FakeMemory()
    memory.inference = inference  # the registry's site map, which the fake inference keeps
    calls: dict[str, list[Any]] = {"rollouts": [], "demos": []}

    def fake_demo(
        client: Any, pool: Any, task: str, domain: str, env_seed: int, episode_id: str, every: int
    ) -> DemoResult:
        calls["demos"].append((task, domain, env_seed))
        memory.episodes[episode_id] = 5
        return DemoResult(episode_id, task, domain, env_seed, True, 20, 5)

    def fake_rollout(
        client: Any,
        pool: Any,
        task: str,
        domain: str,
        env_seed: int,
        episode_id: str,
        replan_every: int,
        store: bool,
        record_frames: bool = False,
        site: str | None = None,
        steer: bool | None = None,
        max_steps: int | None = None,
        intervene: Any = None,
    ) -> EpisodeRecord:
        calls["rollouts"].append(
            {
                "task": task,
                "domain": domain,
                "env_seed": env_seed,
                "store": store,
                "site": site,
                "steer": steer,
                "adapter": inference.active,
                "episode_id": episode_id,
                "max_steps": max_steps,
                "intervene": intervene,
            }
        )
        record = EpisodeRecord(
            episode_id,
            task,
            domain,
            "do it",
            env_seed,
            success=env_seed % 2 == 0,
            steps=10,
            executed_actions=np.zeros((10, 7), np.float32),
            query_steps=[0, 4, 8],
            adapter_ids=[inference.active] * 3,
            routes=[(site or "target", "explicit" if site else "routed")] * 3,
        )
        # an operator who watches fails only what it takes over: here, every failure, 4 steps in
        record.intervened = intervene is not None and not record.success
        if record.intervened:
            record.steps = 4
        elif max_steps is not None and not record.success:  # cut at the operator's step budget
            record.steps = max_steps
        if record_frames:  # the runtime's record: T + 1 frames and states, the final one included
            record.frames = [np.full((16, 16, 3), env_seed % 256, np.uint8) for _ in range(11)]
            record.states = [np.full(18, step, np.float32) for step in range(11)]
        if store:
            memory.episodes[episode_id] = 3
            inference.count_outcome()
            record.report = SimpleNamespace(adaptation_job_id=None, experience_ids=[1, 2, 3])
        return record

    def fake_takeover(
        client: Any, pool: Any, task: str, domain: str, env_seed: int, episode_id: str, every: int
    ) -> DemoResult:
        """The operator completes every takeover but of `knock_over_can`."""
        calls.setdefault("takeovers", []).append((task, env_seed, episode_id))
        if task == "knock_over_can":
            return DemoResult(episode_id, task, domain, env_seed, False, 50, 0)
        memory.episodes[episode_id] = 4
        return DemoResult(episode_id, task, domain, env_seed, True, 12, 4)

    monkeypatch.setattr(experiment_module, "post_demonstration", fake_demo)
    monkeypatch.setattr(experiment_module, "post_takeover", fake_takeover)
    monkeypatch.setattr(experiment_module, "rollout", fake_rollout)
    monkeypatch.setattr(experiment_module, "buffer_contents", lambda memory: [])
    monkeypatch.setattr(
        experiment_module,
        "measure",
        lambda *a, **k: {
            "queries": 1,
            "k": 5,
            "mean_topk_similarity": 0.9,
            "random_similarity": 0.5,
            "same_task_fraction": 1.0,
        },
    )
    return {"inference": inference, "memory": memory, "calls": calls}


def _experiment(tmp_path: Path, fakes: dict[str, Any], **changes: Any) -> Experiment:
    config = preset(
        "quick",
        **{
            "counts": COUNTS,
            "tasks": ("stack_bowls", "knock_over_can"),
            "methods": ("naive", "full"),
            "videos": 0,
            **changes,
        },
    )
    ledger = Ledger(tmp_path / "units.jsonl")
    return Experiment(config, "t", tmp_path, fakes["inference"], fakes["memory"], ledger)


def test_every_method_adapts_from_the_same_data_and_is_evaluated_under_its_adapter(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    experiment = _experiment(tmp_path, fakes)
    experiment.run()
    inference, memory, calls = fakes["inference"], fakes["memory"], fakes["calls"]
    assert [job["method"] for job in inference.jobs] == ["naive", "full"]
    assert inference.jobs[0]["episode_ids"] == inference.jobs[1]["episode_ids"]
    assert len(inference.jobs[0]["episode_ids"]) == 3 + 2  # 3 demonstrations, 1 attempt per task
    assert all(job["activate"] is False for job in inference.jobs)
    evals = [r for r in calls["rollouts"] if not r["store"]]
    per_adapter = {a: [r for r in evals if r["adapter"] == a] for a in (None, "adapter-1", "adapter-2")}
    # base, naive and full each: 2 tasks x (2 in-distribution + 1 OOD + 1 source)
    assert [len(v) for v in per_adapter.values()] == [8, 8, 8]
    # the same evaluation layouts for every model, none of them a data layout
    layouts = [sorted((r["task"], r["domain"], r["env_seed"]) for r in v) for v in per_adapter.values()]
    assert layouts[0] == layouts[1] == layouts[2]
    data_seeds = {seed for _, _, seed in calls["demos"]} | {
        r["env_seed"] for r in calls["rollouts"] if r["store"]
    }
    assert not data_seeds & {r["env_seed"] for r in evals}
    # stored rollouts (attempts, probes) ran on the base model only; the seed's data was deleted after
    assert all(r["adapter"] is None for r in calls["rollouts"] if r["store"])
    assert sorted(memory.episodes) == sorted(
        f"t-source.{task}.0" for task in ("stack_bowls", "knock_over_can")
    )
    adaptations = [d for k, d in experiment.ledger.items("s0/adapt/")]
    assert [a["triplet_fraction"] for a in adaptations] == [0.75, 0.75]
    assert "losses" not in adaptations[0]["metrics"]


def test_a_variant_adapts_on_the_same_data_as_its_method_with_its_own_overrides(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    experiment = _experiment(
        tmp_path, fakes, methods=("full",), overrides={"steps": 5}, variants={"full@w3": {"demo_weight": 3}}
    )
    experiment.run()
    jobs = fakes["inference"].jobs
    assert [(job["method"], job["overrides"]) for job in jobs] == [
        ("full", {"steps": 5}),
        ("full", {"steps": 5, "demo_weight": 3}),
    ]
    assert jobs[0]["episode_ids"] == jobs[1]["episode_ids"]
    evals = [r for r in fakes["calls"]["rollouts"] if not r["store"]]
    layouts = {
        adapter: sorted((r["task"], r["env_seed"]) for r in evals if r["adapter"] == adapter)
        for adapter in (None, "adapter-1", "adapter-2")
    }
    assert layouts[None] == layouts["adapter-1"] == layouts["adapter-2"]
    assert "@" not in " ".join(r.get("episode_id", "") for r in fakes["calls"]["rollouts"])


def test_an_online_variant_runs_its_own_loop_as_its_method(tmp_path: Path, fakes: dict[str, Any]) -> None:
    experiment = _experiment(
        tmp_path, fakes, methods=("full",), online_cycles=1, variants={"full@demos": {"demo_anchors": True}}
    )
    experiment.run()
    jobs = fakes["inference"].jobs
    assert [(job["method"], job["overrides"]) for job in jobs] == [
        ("full", {}),
        ("full", {"demo_anchors": True}),
    ]
    assert {d["model"] for _, d in experiment.ledger.items("s0/online/") if "model" in d} == {
        "full",
        "full@demos",
    }


def test_steered_arms_run_after_the_sites_data_on_the_same_layouts(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    experiment = _experiment(tmp_path, fakes, steer=("base", "full"))
    seen: list[str] = []
    experiment.progress = seen.append
    experiment.run()
    assert len(seen) == experiment.total_units()
    calls = fakes["calls"]["rollouts"]
    evals = [r for r in calls if not r["store"]]
    steered = [r for r in evals if r["steer"]]
    assert {r["adapter"] for r in steered} == {None, "adapter-2"}  # the base, then full's adapter
    assert all(r["steer"] is False for r in evals if not r["steer"])  # the others ask for none
    first_steered = calls.index(steered[0])
    assert any(r["store"] for r in calls[:first_steered])  # the site's attempts were stored before
    base_layouts = sorted(
        (r["task"], r["env_seed"]) for r in evals if r["adapter"] is None and not r["steer"]
    )
    assert sorted((r["task"], r["env_seed"]) for r in steered if r["adapter"] is None) == base_layouts
    from expres.schemas.inference import EPISODE_ID_PATTERN

    assert all(re.match(EPISODE_ID_PATTERN, r["episode_id"]) for r in calls)  # what the service accepts
    keys = [k for k, _ in experiment.ledger.items("s0/eval/")]
    assert any(k.startswith("s0/eval/base+steer/") for k in keys)
    assert any(k.startswith("s0/eval/full+steer/") for k in keys)
    with pytest.raises(ValueError, match="steer names models"):
        _experiment(tmp_path, fakes, steer=("no_replay",))


def test_under_auto_the_steered_arms_leave_it_to_the_service(tmp_path: Path, fakes: dict[str, Any]) -> None:
    experiment = _experiment(tmp_path, fakes, steer=("full",), steering_mode="auto")
    experiment.run()
    evals = [r for r in fakes["calls"]["rollouts"] if not r["store"]]
    assert {r["steer"] for r in evals if r["adapter"] == "adapter-2"} == {False, None}
    assert all(r["steer"] is False for r in evals if r["adapter"] != "adapter-2")
    with pytest.raises(ValueError, match="steering_mode"):
        _experiment(tmp_path, fakes, steering_mode="sometimes")


@pytest.mark.parametrize("online_cycles", [0, 1])
def test_each_experiment_seed_is_evaluated_on_its_own_layouts(
    tmp_path: Path, fakes: dict[str, Any], online_cycles: int
) -> None:
    """Seed s evaluates on SeedPlan(s)'s layouts (shared by its models), not on another seed's."""
    experiment = _experiment(tmp_path, fakes, seeds=2, online_cycles=online_cycles)
    experiment.run()
    tasks, counts = experiment.config.tasks, experiment.config.counts
    splits = ("in_distribution",) if online_cycles else SPLITS  # the online loop: fixed target layouts

    def layouts(seed: int) -> set[int]:
        plan = SeedPlan(seed)
        return {
            plan.evaluation(split, task_index, episode)
            for split in splits
            for task_index in range(len(tasks))
            for episode in range(
                counts.eval_in_distribution if online_cycles else experiment.config.eval_count(split)
            )
        }

    evaluated = {
        seed: {
            r["env_seed"]
            for r in fakes["calls"]["rollouts"]
            if not r["store"] and r["episode_id"].startswith(f"t-s{seed}.")
        }
        for seed in (0, 1)
    }
    assert evaluated == {0: layouts(0), 1: layouts(1)} and not layouts(0) & layouts(1)


def test_memory_that_changed_between_methods_stops_the_run(tmp_path: Path, fakes: dict[str, Any]) -> None:
    inference = fakes["inference"]
    original = inference.wait_for_adaptation

    def leaky_wait(job_id: str, timeout: float) -> Any:
        fakes["memory"].episodes["stray"] = 1  # something wrote to the memory during the first method
        return original(job_id, timeout)

    inference.wait_for_adaptation = leaky_wait
    with pytest.raises(ExperimentError, match="same memory"):
        _experiment(tmp_path, fakes).run()


def test_kept_rollouts_are_a_lerobot_dataset_of_every_evaluation(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    from expres.clients.data import LeRobotDataset

    experiment = _experiment(tmp_path, fakes, keep_rollouts=True, image_size=16)
    experiment.run()
    evals = [r for r in fakes["calls"]["rollouts"] if not r["store"]]
    dataset = LeRobotDataset(tmp_path / "rollouts")
    assert len(dataset.episodes) == len(evals) == 24
    policies = [dataset.meta(i).extra["policy"] for i in dataset.episodes]
    assert sorted(set(policies)) == ["base", "full", "naive"]
    for index, call in zip(dataset.episodes, evals, strict=True):
        meta = dataset.meta(index)
        assert meta.length == 10  # the executed steps, not the final frame
        assert (meta.extra["domain"], meta.extra["env_seed"]) == (call["domain"], call["env_seed"])
        assert meta.extra["success"] == (call["env_seed"] % 2 == 0)
        read = dataset.read_episode(index, ["observation.images.front"], ["observation.state"])
        assert read.columns["observation.state"][:, 0].tolist() == list(range(10))
    # A resumed run (every unit done) keeps the dataset as it is.
    experiment.ledger.close()
    again = _experiment(tmp_path, fakes, keep_rollouts=True, image_size=16)
    again.run()
    assert len(LeRobotDataset(tmp_path / "rollouts").episodes) == 24


def test_rerun_resumes_without_redoing_units(tmp_path: Path, fakes: dict[str, Any]) -> None:
    first = _experiment(tmp_path, fakes)
    first.run()
    first.ledger.close()
    rollouts, jobs = len(fakes["calls"]["rollouts"]), len(fakes["inference"].jobs)
    second = _experiment(tmp_path, fakes)
    second.run()
    assert len(fakes["calls"]["rollouts"]) == rollouts and len(fakes["inference"].jobs) == jobs


def test_interrupted_stored_unit_is_cleaned_and_retried_under_a_new_id(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    experiment = _experiment(tmp_path, fakes)
    key = "s0/attempt/stack_bowls/0"
    stale = experiment.episode_id(key)
    experiment.ledger.start(key, episode_id=stale, attempt=0)
    fakes["memory"].episodes[stale] = 2  # half-written before the crash
    data = experiment._stored_rollout(key, 0, "stack_bowls", "target", 3_000_000)
    assert stale in fakes["memory"].deleted and stale not in fakes["memory"].episodes
    assert data["episode_id"] == stale + "-r1"


def test_an_evaluation_served_by_the_wrong_adapter_stops_the_run(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    experiment = _experiment(tmp_path, fakes)
    fakes["inference"].active = "someone-elses-adapter"
    with pytest.raises(ExperimentError, match="expected every chunk from one of"):
        experiment.evaluate(0, "base", adapter_id=None)


def test_total_units_matches_the_units_run(tmp_path: Path, fakes: dict[str, Any]) -> None:
    experiment = _experiment(tmp_path, fakes)
    seen: list[str] = []
    experiment.progress = seen.append
    experiment.run()
    assert len(seen) == experiment.total_units()


def test_source_memory_ends_its_own_cycle(tmp_path: Path, fakes: dict[str, Any]) -> None:
    """Prior knowledge is an earlier cycle: replay draws it, -E does not, the gate scores on it."""
    experiment = _experiment(tmp_path, fakes)
    experiment.seed_memory()
    experiment.seed_memory()  # resumed: no second boundary
    assert fakes["memory"].cycle == 1


def test_online_loop_on_the_site_adapts_on_each_round_and_serves_the_new_adapter(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    from expres.clients.runner.report import online_table
    from expres.clients.runner.results import build_results

    inference, memory, calls = fakes["inference"], fakes["memory"], fakes["calls"]
    inference.refuse = {"job-2"}  # naive's second adaptation is refused by the gate
    experiment = _experiment(tmp_path, fakes, online_cycles=2, online_anchors="site", online_promotion="gate")
    seen: list[str] = []
    experiment.progress = seen.append
    experiment.run()
    assert len(seen) == experiment.total_units()
    assert [job["method"] for job in inference.jobs] == ["naive", "naive", "full", "full"]
    # each job is activated by the runner, and trains on every episode of the site so far: the
    # demonstrations, then one more round of attempts per cycle
    assert all(job["activate"] is False for job in inference.jobs)
    stored = [r for r in calls["rollouts"] if r["store"]]
    for job, rounds in zip(inference.jobs, (1, 2, 1, 2), strict=True):
        method = job["method"]
        attempts = [r["episode_id"] for r in stored if f".online.{method}." in r["episode_id"]]
        demos = [e for e in job["episode_ids"] if ".demo." in e]
        assert demos and all(f".online.{method}.demo." in e for e in demos)
        assert job["episode_ids"] == demos + attempts[: 2 * rounds]
    assert len(stored) == 2 * 3 * 2  # 2 methods x 3 rounds x 2 tasks x 1 attempt
    naive, full = stored[:6], stored[6:]
    # rounds: base, then the first adapter, then (naive's second refused) still the first / the second
    assert [r["adapter"] for r in naive] == [None, None, "adapter-1", "adapter-1", "adapter-1", "adapter-1"]
    assert [r["adapter"] for r in full] == [None, None, "adapter-3", "adapter-3", "adapter-4", "adapter-4"]
    # the same layouts for both methods, round by round, and new layouts every round
    assert [r["env_seed"] for r in naive] == [r["env_seed"] for r in full]
    assert len({r["env_seed"] for r in naive}) == 6
    # every online episode was deleted afterwards; only the source memory is left
    assert sorted(memory.episodes) == sorted(f"t-source.{t}.0" for t in ("stack_bowls", "knock_over_can"))
    results = build_results(experiment.ledger, experiment.config, "t", "expres experiment --online", [])
    assert len(results["online_attempts"]) == 12 and len(results["online_adaptations"]) == 4
    # Before every round, the serving policy on the same fixed layouts (stored nowhere), under its adapter
    evaluations = results["online_evaluations"]
    per_round = COUNTS.eval_in_distribution * 2
    assert len(evaluations) == 2 * 3 * per_round
    layouts = [
        sorted(e["env_seed"] for e in evaluations if e["online"].endswith("/full") and e["cycle"] == c)
        for c in range(3)
    ]
    assert layouts[0] == layouts[1] == layouts[2] and len(set(layouts[0])) == per_round
    assert [e["adapter_id"] for e in evaluations if e["online"].endswith("/full")][::per_round] == [
        None,
        "adapter-3",
        "adapter-4",
    ]
    unstored = [r for r in calls["rollouts"] if not r["store"]]
    assert len(unstored) == len(evaluations)
    table = "\n".join(online_table(results))
    assert "0 (base)" in table and "2 (after 2 cycle(s))" in table
    assert "Fixed evaluation layouts in target" in table and "Round's own attempts in target" in table
    assert "gate passed 1 of 2" in table and "gate passed 2 of 2" in table
    from expres.clients.runner.figures import online_curves

    assert online_curves(results, tmp_path / "online.png") == tmp_path / "online.png"
    assert (tmp_path / "online.png").stat().st_size > 1000


def test_the_online_loop_evaluates_a_steered_method_twice_per_round(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    from expres.clients.runner.report import online_table
    from expres.clients.runner.results import build_results

    experiment = _experiment(tmp_path, fakes, online_cycles=1, online_promotion="gate", steer=("full",))
    seen: list[str] = []
    experiment.progress = seen.append
    experiment.run()
    assert len(seen) == experiment.total_units()
    calls = fakes["calls"]["rollouts"]
    assert all(r["steer"] is False for r in calls if r["store"])  # the attempts: unsteered data
    steered = [r for r in calls if r["steer"]]
    assert steered and all(".online.full." in r["episode_id"] for r in steered)
    results = build_results(experiment.ledger, experiment.config, "t", "expres experiment --online", [])
    plain, with_steering = results["online_evaluations"], results["online_steered_evaluations"]
    assert len(with_steering) == len([e for e in plain if e["online"].endswith("/full")])
    assert sorted((e["cycle"], e["env_seed"]) for e in with_steering) == sorted(
        (e["cycle"], e["env_seed"]) for e in plain if e["online"].endswith("/full")
    )
    assert "steered by the site's stored successes" in "\n".join(online_table(results))
    with pytest.raises(ValueError, match="round 0 is the base"):
        _experiment(tmp_path, fakes, online_cycles=1, steer=("base",))


def test_online_loop_on_the_rounds_data_alone(tmp_path: Path, fakes: dict[str, Any]) -> None:
    """`online_anchors` cycle (the default): no episode list, the job takes the current cycle (the last
    round)."""
    experiment = _experiment(tmp_path, fakes, online_cycles=2)
    experiment.run()
    jobs = fakes["inference"].jobs
    assert len(jobs) == 4 and all(job.get("episode_ids") is None for job in jobs)


def test_online_loop_puts_each_candidate_on_canary_and_serves_what_the_outcomes_decide(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    """Canary promotion (the default): a gate-passed adapter does not serve at once; the next round's
    stored attempts are its evidence, the round goes on past its planned attempts until the canary
    decides, and the evaluation after the round measures what the site serves then."""
    from expres.clients.runner.report import online_table
    from expres.clients.runner.results import build_results

    inference, calls = fakes["inference"], fakes["calls"]
    inference.worse = {"adapter-2"}  # naive's second candidate is rolled back
    inference.canary_episodes = 5  # more than one round's 2 planned attempts: extra attempts needed
    experiment = _experiment(tmp_path, fakes, online_cycles=2)
    experiment.run()
    assert inference.decisions == [
        ("adapter-1", "promoted"),
        ("adapter-2", "rolled_back"),
        ("adapter-3", "promoted"),
        ("adapter-4", "promoted"),
    ]
    results = build_results(experiment.ledger, experiment.config, "t", "expres experiment --online", [])
    naive = [e for e in results["online_evaluations"] if e["online"].endswith("/naive")]
    # round 0: the base; round 1: adapter-1 promoted; round 2: adapter-2 rolled back, adapter-1 stays
    assert [e["adapter_id"] for e in naive][:: len(naive) // 3] == [None, "adapter-1", "adapter-1"]
    canaries = results["online_canaries"]
    assert len(canaries) == 4 and all(c["extra_rounds"] >= 1 for c in canaries)
    extra = [r for r in calls["rollouts"] if r["store"] and ".x" in r["episode_id"]]
    for method in ("naive", "full"):  # each method's extra attempts: layouts of their own, never repeated
        mine = [r["env_seed"] for r in extra if f".online.{method}." in r["episode_id"]]
        assert mine and len(set(mine)) == len(mine)
    planned = {r["env_seed"] for r in calls["rollouts"] if r["store"] and ".x" not in r["episode_id"]}
    assert not planned & {r["env_seed"] for r in extra}
    assert "canaries: seed 0 round 1: promoted" in "\n".join(online_table(results))


def test_online_loop_adapts_only_when_the_trigger_fires(tmp_path: Path, fakes: dict[str, Any]) -> None:
    fakes["inference"].fires = False
    experiment = _experiment(tmp_path, fakes, online_cycles=2, methods=("full",))
    experiment.run()
    assert fakes["inference"].jobs == []
    assert all(r["adapter"] is None for r in fakes["calls"]["rollouts"] if r["store"])


def test_the_operator_takes_over_failed_attempts_and_the_loop_trains_on_what_it_completed(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    from expres.clients.runner.report import online_table, protocol_section
    from expres.clients.runner.results import build_results

    inference, memory, calls = fakes["inference"], fakes["memory"], fakes["calls"]
    counts = EpisodeCounts(1, 2, 3, 1, 1, 1, 1)
    experiment = _experiment(
        tmp_path,
        fakes,
        counts=counts,
        methods=("full",),
        online_cycles=1,
        online_anchors="site",
        online_promotion="gate",
        takeover_after=40,
    )
    experiment.run()
    stored = [r for r in calls["rollouts"] if r["store"]]
    unstored = [r for r in calls["rollouts"] if not r["store"]]
    # the operator watches the site's attempts only: evaluations run the robot's full budget
    assert {r["max_steps"] for r in stored} == {40} and {r["max_steps"] for r in unstored} == {None}
    failed = [r for r in stored if r["env_seed"] % 2]
    assert failed, "the fake's layouts must give some failures"
    # one takeover per failed attempt, right after it, on its layout, under an episode id of its own
    assert [(t[0], t[1]) for t in calls["takeovers"]] == [(r["task"], r["env_seed"]) for r in failed]
    assert all(".takeover." in t[2] for t in calls["takeovers"])
    takeovers = dict(experiment.ledger.items("s0/online/full/c0/takeover/"))
    attempts = dict(experiment.ledger.items("s0/online/full/c0/attempt/"))
    assert {k.replace("/takeover/", "/attempt/") for k in takeovers} == {
        k for k, a in attempts.items() if a["taken_over"]
    }
    assert all(not attempts[k.replace("/takeover/", "/attempt/")]["success"] for k in takeovers)
    # the job after round 0 trains on the completed takeovers (never the failed ones) with the rest
    job = inference.jobs[0]
    completed = [t["episode_id"] for t in takeovers.values() if t["success"]]
    lost = [t["episode_id"] for t in takeovers.values() if not t["success"]]
    assert completed and lost
    assert set(completed) <= set(job["episode_ids"]) and not set(lost) & set(job["episode_ids"])
    # every takeover was deleted with the loop's other episodes
    assert not [e for e in memory.episodes if ".takeover." in e]
    results = build_results(experiment.ledger, experiment.config, "t", "expres experiment --online", [])
    assert len(results["takeovers"]) == len(failed) and not results["online_attempts"][0].get("lost")
    table = "\n".join(online_table(results))
    rounds = sorted({t["cycle"] for t in results["takeovers"]})
    assert "Operator takeovers, completed/taken over" in table
    for cycle in rounds:
        mine = [t for t in results["takeovers"] if t["cycle"] == cycle]
        assert f"round {cycle}: {sum(t['success'] for t in mine)}/{len(mine)}" in table
    setup = "\n".join(protocol_section(results))
    assert "not finished within 40 control steps" in setup
    done = sum(t["success"] for t in results["takeovers"])
    assert f"{done} of {len(failed)} takeovers completed" in setup


def test_the_single_shot_adapts_on_the_completed_takeovers_of_the_base_robots_attempts(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    counts = EpisodeCounts(1, 2, 3, 1, 1, 1, 1)
    experiment = _experiment(tmp_path, fakes, counts=counts, methods=("full",), takeover_after=30)
    experiment.run()
    job = fakes["inference"].jobs[0]
    completed = [t["episode_id"] for _, t in experiment.ledger.items("s0/takeover/") if t["success"]]
    assert completed and set(completed) <= set(job["episode_ids"])
    # the retrieval probes are no attempts at the site: nobody takes them over
    probes = [r for r in fakes["calls"]["rollouts"] if r["domain"] != "target" and r["store"]]
    assert probes and {r["max_steps"] for r in probes} == {None}


def test_without_an_operator_nothing_is_taken_over_and_the_fingerprint_is_as_before(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    experiment = _experiment(tmp_path, fakes, methods=("full",))
    experiment.run()
    assert "takeovers" not in fakes["calls"]
    assert {r["max_steps"] for r in fakes["calls"]["rollouts"]} == {None}
    # a resumed run of a ledger written before operators existed still matches its fingerprint
    config = experiment.config
    before = config.to_dict()
    for name in ("adaptation_timeout_s", "videos", "keep_rollouts", "takeover_after", "takeover_drift"):
        before.pop(name)
    digest = hashlib.sha256(json.dumps(before, sort_keys=True).encode()).hexdigest()[:16]
    assert config.fingerprint() == digest
    assert config.fingerprint() != dataclasses.replace(config, takeover_after=40).fingerprint()


def test_a_takeover_cut_off_by_a_crash_is_deleted_and_recorded_as_not_done(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    experiment = _experiment(tmp_path, fakes, methods=("full",), takeover_after=30)
    key = "s0/attempt/stack_bowls/0"
    experiment.ledger.finish(key, {"episode_id": "a", "success": False, "taken_over": True})
    stale = experiment.episode_id("s0/takeover/stack_bowls/0")
    experiment.ledger.start("s0/takeover/stack_bowls/0", episode_id=stale, attempt=0)
    fakes["memory"].episodes[stale] = 2  # half-posted before the crash
    experiment._stored_rollout(key, 0, "stack_bowls", "target", 3_000_001, operator=True)
    assert stale in fakes["memory"].deleted and stale not in fakes["memory"].episodes
    assert experiment.ledger.get("s0/takeover/stack_bowls/0") == {
        "episode_id": stale,
        "success": False,
        "lost": True,
    }
    assert "takeovers" not in fakes["calls"]  # the state it would drive on from is gone


def test_a_drift_watching_operator_takes_over_where_it_intervened(
    tmp_path: Path, fakes: dict[str, Any]
) -> None:
    from expres.clients.runner.rollouts import DriftWatch

    counts = EpisodeCounts(1, 2, 3, 1, 1, 1, 1)
    experiment = _experiment(tmp_path, fakes, counts=counts, methods=("full",), takeover_drift=3)
    experiment.run()
    stored = [r for r in fakes["calls"]["rollouts"] if r["store"] and r["domain"] == "target"]
    watches = [r["intervene"] for r in stored]
    assert all(isinstance(w, DriftWatch) and w.patience == 3 for w in watches)
    assert len({id(w) for w in watches}) == len(watches)  # a fresh watch per episode
    assert {r["max_steps"] for r in stored} == {None}  # no step budget was asked for
    unwatched = [r for r in fakes["calls"]["rollouts"] if not r["store"] or r["domain"] != "target"]
    assert unwatched and all(r["intervene"] is None for r in unwatched)
    attempts = dict(experiment.ledger.items("s0/attempt/"))
    taken = {k for k, a in attempts.items() if a["taken_over"]}
    assert taken and taken == {k for k, a in attempts.items() if a["intervened"]}
    assert {k.replace("/attempt/", "/takeover/") for k in taken} == set(
        dict(experiment.ledger.items("s0/takeover/"))
    )


def test_the_drift_watch_takes_over_after_its_patience_of_steps_against_the_expert() -> None:
    from expres.clients.runner.rollouts import DriftWatch

    def info(dx: float, grip: float = -1.0) -> dict[str, Any]:
        return {"expert_action": np.array([dx, 0, 0, 0, 0, 0, grip], np.float32)}

    def act(dx: float, grip: float = -1.0) -> np.ndarray:
        return np.array([dx, 0, 0, 0, 0, 0, grip], np.float32)

    watch = DriftWatch(patience=3)
    assert [watch(act(-0.02), info(0.03)) for _ in range(2)] == [False, False]
    assert not watch(act(0.01), info(0.03))  # one step the right way starts the count again
    assert [watch(act(-0.02), info(0.03)) for _ in range(3)] == [False, False, True]
    gripper = DriftWatch(patience=2)
    assert [gripper(act(0.03, grip=1.0), info(0.03, grip=-1.0)) for _ in range(2)] == [False, True]
    # an expert at rest at a waypoint gives no direction to move against
    still = DriftWatch(patience=1)
    assert not still(act(-0.02), info(0.001))
