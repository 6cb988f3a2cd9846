"""The online loop (paper 4.5) of `expres experiment --online K`: rounds of attempts at the site, their
outcomes reported, an adaptation whenever the service's trigger fires, and each candidate promoted by
the gate or a canary; the serving policy evaluated on the same layouts every round."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from expres.clients.runner.config import (
    CANARY_ATTEMPT_BASE,
    CANARY_EXTRA_ATTEMPTS,
    ONLINE_STEERED_EVAL,
    TARGET_DOMAIN,
)
from expres.clients.runner.ledger import ExperimentError, json_number, json_scalars
from expres.clients.runner.seeds import SeedPlan, demo_assignment

if TYPE_CHECKING:
    from expres.clients.runner.experiment import Experiment


class OnlineLoop:
    """One experiment seed's loop, per method; the run's plumbing (ledger, clients, rollouts) is the
    `Experiment`'s."""

    def __init__(self, run: Experiment) -> None:
        self.run = run

    def run_seed(self, seed: int) -> None:
        """Per method, from the same 12 demonstrations and the step-0 memory: rounds of attempts in
        `target` with whatever adapter serves, each round's outcomes reported, and an adaptation on that
        round's data whenever the service's trigger rule holds (activated if the gate passes). Every
        method meets the same layouts in the same round; its episodes are deleted afterwards."""
        plan = SeedPlan(seed, self.run.config.seed_plan)
        for method in self.run.config.adapted_models:
            prefix = f"s{seed}/online/{method}"
            self.run.inference.deactivate_adapter()
            for task_index, episode in demo_assignment(
                self.run.config.counts.target_demos, len(self.run.config.tasks)
            ):
                task = self.run.config.tasks[task_index]
                self.run._demo(
                    f"{prefix}/demo/{task}/{episode}",
                    task,
                    TARGET_DOMAIN,
                    plan.target_demo(task_index, episode),
                )
            for cycle in range(self.run.config.online_cycles + 1):
                # The round's attempts first: under canary promotion they are the evidence that
                # decides the last adaptation's candidate, so the evaluation after them measures what
                # the site serves once it decided (with the gate alone, the order changes nothing).
                self._round(seed, plan, prefix, cycle)
                self._evaluate(seed, plan, prefix, cycle)
                if cycle < self.run.config.online_cycles:
                    self._adapt(seed, method, prefix, cycle)
            self.run.inference.deactivate_adapter()
            self.run._cleanup_prefix(f"{prefix}/")

    def _evaluate(self, seed: int, plan: SeedPlan, prefix: str, cycle: int) -> None:
        """The serving policy of round `cycle` on the same target layouts every round (the single-shot
        evaluation's in-distribution layouts), stored nowhere: the curve then compares policies, not
        the luck of each round's layouts."""
        serving = self.run._serve(self._serving(prefix, cycle))
        method = prefix.rsplit("/", 1)[-1]
        kinds = ("eval", ONLINE_STEERED_EVAL) if method in self.run.config.steer else ("eval",)
        for kind in kinds:
            for episode in range(self.run.config.counts.eval_in_distribution):
                for task_index, task in enumerate(self.run.config.tasks):
                    key = f"{prefix}/c{cycle}/{kind}/{task}/{episode}"
                    if key in self.run.ledger:
                        self.run.progress(f"skip {key}")
                        continue
                    env_seed = plan.evaluation("in_distribution", task_index, episode)
                    record = self.run._unstored_rollout(
                        key,
                        task,
                        TARGET_DOMAIN,
                        env_seed,
                        serving,
                        record_frames=self.run.rollouts is not None,
                        steer=self.run._steer(kind != "eval"),
                    )
                    if self.run.rollouts is not None:
                        self.run._keep_rollout(key, f"{method}/c{cycle}", record, env_seed)
                    self.run.ledger.finish(
                        key,
                        {
                            "seed": seed,
                            "online": prefix,
                            "cycle": cycle,
                            "task": task,
                            "env_seed": env_seed,
                            "episode": episode,
                            "success": record.success,
                            "adapter_id": serving,
                            "steered_queries": record.steered_queries,
                            **self.run._route_facts(record),
                        },
                    )
                    self.run.progress(f"online {kind} {task}: {'success' if record.success else 'failure'}")

    def _round(self, seed: int, plan: SeedPlan, prefix: str, cycle: int) -> None:
        """The round's attempts in `target`, stored. While the last adaptation's candidate is on canary
        at the site, the service splits these episodes between it and the incumbent, and the round goes
        on past its planned attempts (on layouts of their own) until the outcomes decide."""
        per_task = self.run.config.counts.attempts_per_task
        canary_key = f"{prefix}/c{cycle}/canary"
        candidate = self._candidate(prefix, cycle)
        if candidate is None or canary_key in self.run.ledger:
            serving = self.run._serve(self._serving(prefix, cycle))  # a resumed run serves what it served
        else:
            serving = None  # both arms serve: each attempt records which one it got
        extra = {"cycle": cycle, "online": prefix}
        for episode in range(per_task):
            for task_index, task in enumerate(self.run.config.tasks):
                self.run._stored_rollout(
                    f"{prefix}/c{cycle}/attempt/{task}/{episode}",
                    seed,
                    task,
                    TARGET_DOMAIN,
                    plan.attempt(task_index, cycle * per_task + episode),
                    extra={**extra, "adapter_id": serving},
                    operator=True,
                )
        if candidate is None or canary_key in self.run.ledger:
            return
        more = 0
        while self._canary_running():
            if more >= CANARY_EXTRA_ATTEMPTS:
                raise ExperimentError(
                    f"{canary_key}: the canary did not decide in {more} extra attempts per task"
                )
            for task_index, task in enumerate(self.run.config.tasks):
                self.run._stored_rollout(
                    f"{prefix}/c{cycle}/attempt/{task}/x{more}",
                    seed,
                    task,
                    TARGET_DOMAIN,
                    plan.attempt(task_index, CANARY_ATTEMPT_BASE + cycle * CANARY_EXTRA_ATTEMPTS + more),
                    extra={**extra, "adapter_id": None, "canary_extra": True},
                    operator=True,
                )
                if not self._canary_running():
                    break
            more += 1
        site = self._site_state()
        decided = site.last_canary if site is not None else None
        serving_now = site.adapter.id if site is not None and site.adapter is not None else None
        self.run.ledger.finish(
            canary_key,
            {
                "seed": seed,
                "online": prefix,
                "cycle": cycle,
                "candidate": candidate,
                "decision": None if decided is None else decided.decision,
                "candidate_arm": None if decided is None else decided.candidate.model_dump(),
                "incumbent_arm": None if decided is None else decided.incumbent.model_dump(),
                "p_candidate_better": None if decided is None else decided.p_candidate_better,
                "extra_rounds": more,
                "serving_adapter_id": serving_now,
            },
        )
        self.run.progress(f"online canary cycle {cycle}: {None if decided is None else decided.decision}")

    def _site_state(self) -> Any:
        return next((s for s in self.run.memory.site_map().sites if s.site == TARGET_DOMAIN), None)

    def _canary_running(self) -> bool:
        site = self._site_state()
        return site is not None and site.canary is not None

    def _candidate(self, prefix: str, cycle: int) -> str | None:
        """The candidate the previous cycle's adaptation put on canary, if it did."""
        previous = self.run.ledger.get(f"{prefix}/c{cycle - 1}/adapt") if cycle else None
        return previous.get("canary_candidate") if previous else None

    def _adapt(self, seed: int, model: str, prefix: str, cycle: int) -> None:
        key = f"{prefix}/c{cycle}/adapt"
        if key in self.run.ledger:
            self.run.progress(f"skip {key}")
            return
        serving = self._serving(prefix, cycle)
        trigger = self.run.inference.adaptation_trigger()
        result: dict[str, Any] = {
            "seed": seed,
            "model": model,
            "cycle": cycle,
            "online": prefix,
            "trigger_success_rate": trigger.success_rate,
            "fired": trigger.fires,
        }
        if trigger.fires:
            method_name, overrides = self.run.config.adaptation_of(model)
            job = self.run._resume_job(key)
            if job is None:
                job = self.run.inference.create_adaptation(
                    method=method_name,
                    preset=self.run.config.adaptation_preset,
                    overrides=overrides,
                    episode_ids=self._site_episodes(prefix)
                    if self.run.config.online_anchors == "site"
                    else None,
                    activate=False,  # activated below when the gate passes, before the next round
                    exclusive=True,
                )
                self.run.ledger.start(key, job_id=job.id)
            job = self.run.inference.wait_for_adaptation(job.id, timeout=self.run.config.adaptation_timeout_s)
            gate = job.gate or {}
            result.update(
                job_id=job.id,
                state=job.state,
                adapter_id=job.adapter_id if job.state == "succeeded" else None,
                gate_passed=gate.get("passed"),
                gate=json_scalars(gate),
                wall_time_s=json_number((job.metrics or {}).get("wall_time_s")),
                error=job.error,
            )
            if job.state == "succeeded" and gate.get("passed") and job.adapter_id is not None:
                if self.run.config.online_promotion == "canary":
                    # It serves half of the next round's episodes; their outcomes decide.
                    self.run.inference.start_canary(job.adapter_id)
                    result["canary_candidate"] = job.adapter_id
                else:
                    serving = job.adapter_id
            else:
                self.run.notes.append(
                    f"{key}: adaptation {job.state}, gate {gate.get('passed')}: kept {serving}"
                )
        result["serving_adapter_id"] = serving
        self.run.ledger.finish(key, result)
        self.run.progress(f"online {model} cycle {cycle}: " + ("adapted" if trigger.fires else "no trigger"))

    def _site_episodes(self, prefix: str) -> list[str]:
        """Every episode the loop has stored at the site so far: the demonstrations and takeovers the
        expert completed and every attempt of every round (failures included: THCL's negatives)."""
        return [
            data["episode_id"]
            for unit, data in self.run.ledger.items(f"{prefix}/")
            if "/attempt/" in unit or (("/demo/" in unit or "/takeover/" in unit) and data.get("success"))
        ]

    def _serving(self, prefix: str, cycle: int) -> str | None:
        """The adapter that serves at the site after round `cycle`'s attempts: what its canary decided,
        else what the previous cycle's adaptation left serving."""
        decided = self.run.ledger.get(f"{prefix}/c{cycle}/canary")
        if decided is not None:
            return decided.get("serving_adapter_id")
        previous = self.run.ledger.get(f"{prefix}/c{cycle - 1}/adapt") if cycle else None
        return previous.get("serving_adapter_id") if previous else None
