"""`expres experiment`: the paper's protocol through the running services, one ledger unit at a time.

  0. memory seeded with source-domain expert demonstrations (the replay buffer's prior tasks), once;
  per experiment seed:
  1. the base policy evaluated on target (in-distribution), each task's OOD domain, and source;
  2. target expert demonstrations posted, and the base robot's own attempts reported as outcomes;
  3. one adaptation per method from that same data and memory, each adapter activated in turn and
     evaluated like step 1, then deactivated; retrieval quality and storage measured;
  then the seed's episodes are deleted, so the next seed starts from the step-0 memory again.

Evaluations query with `record: false`: the service stores nothing of them, so every method adapts
from the same memory (checked before each adaptation). Each adapter serves only its site (`target`):
routed evaluations name no site, and the memory routes each episode to the site its first frame
resembles (source episodes to the base); `--routing global` names the site on every query instead, so
the one adapter serves everywhere. Each evaluation unit records which adapter served it and how. Units are recorded in the ledger as they
finish; a rerun with the same run id skips what is done and cleans up what a crash left half-done.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from expres.clients.runner.config import (
    BASE,
    STEERED,
    TARGET_DOMAIN,
    ExperimentConfig,
    Split,
    domain_of,
    steered,
)
from expres.clients.runner.ledger import ExperimentError, Ledger, json_number, json_scalars
from expres.clients.runner.online import OnlineLoop
from expres.clients.runner.retrieval_quality import buffer_contents, measure
from expres.clients.runner.rollouts import (
    DEMO_RETRIES,
    DriftWatch,
    EnvPool,
    post_demonstration,
    post_takeover,
    rollout,
)
from expres.clients.runner.seeds import SeedPlan, demo_assignment
from expres.clients.runtime import EpisodeRecord

Progress = Callable[[str], None]  # called once per unit, done or skipped, with a short description


@dataclass
class Experiment:
    config: ExperimentConfig
    run_id: str
    run_dir: Path
    inference: Any  # ExpresClient
    memory: Any  # MemoryClient
    ledger: Ledger
    progress: Progress = lambda _: None  # noqa: E731
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.pool = EnvPool(self.config.image_size)
        self.rollouts: Any = None  # a LeRobotWriter when the config keeps rollouts
        if self.config.keep_rollouts:
            from expres.clients.data.transfer import rollout_writer  # pyarrow and PyAV, only when kept

            self.rollouts = rollout_writer(self.run_dir / "rollouts", self.config.image_size)

    # --- plan ------------------------------------------------------------------------------------------
    def total_units(self) -> int:
        c, counts = self.config, self.config.counts
        tasks = len(c.tasks)
        if c.online_cycles:
            rounds = (c.online_cycles + 1) * tasks * (counts.attempts_per_task + counts.eval_in_distribution)
            per_method = counts.target_demos + rounds + c.online_cycles
            steered_evals = len(c.steer) * (c.online_cycles + 1) * tasks * counts.eval_in_distribution
            return (
                tasks * counts.source_demos_per_task
                + c.seeds * len(c.adapted_models) * per_method
                + c.seeds * steered_evals
            )
        per_seed = (
            counts.target_demos + tasks * counts.attempts_per_task + tasks * counts.retrieval_probes_per_task
        )
        for model in c.models:
            per_seed += sum(tasks * c.eval_count(split) for split in c.eval_splits(model))
        per_seed += len(c.adapted_models) + 2  # adaptations, retrieval measurement, cleanup
        return tasks * counts.source_demos_per_task + c.seeds * per_seed

    def episode_id(self, key: str) -> str:
        """Episode ids of a run are its unit keys, prefixed by the run id (the service's id alphabet)."""
        return f"{self.run_id}-{key}".replace("/", ".").replace("=", "-").replace("+", "-").replace("@", "-")

    # --- run -------------------------------------------------------------------------------------------
    def run(self) -> None:
        try:
            with self._timed("seed_memory_s"):
                self.seed_memory()
            for seed in range(self.config.seeds):
                if self.config.online_cycles:
                    OnlineLoop(self).run_seed(seed)
                else:
                    self.run_seed(seed)
        finally:
            self.pool.close()
            if self.rollouts is not None and len(self.rollouts):
                self.rollouts.finish()

    def seed_memory(self) -> None:
        """Step 0: source-domain demonstrations of every task, shared by all experiment seeds, then one
        cycle boundary: they are what the robot knew before this site (earlier cycles), so replay draws
        them, -E does not, and the forgetting gate scores on them."""
        plan = SeedPlan(0, self.config.seed_plan)
        for task_index, task in enumerate(self.config.tasks):
            for episode in range(self.config.counts.source_demos_per_task):
                key = f"source/{task}/{episode}"
                self._demo(key, task, "source", plan.source_demo(task_index, episode))
        if "step0/cycle" not in self.ledger:
            cycle = self.memory.advance_cycle().cycle
            self.ledger.finish("step0/cycle", {"cycle": cycle})

    def run_seed(self, seed: int) -> None:
        plan = SeedPlan(seed, self.config.seed_plan)
        prefix = f"s{seed}"
        self.inference.deactivate_adapter()
        with self._timed(f"{prefix}/evaluate_base_s"):
            self.evaluate(seed, BASE, adapter_id=None)
        with self._timed(f"{prefix}/collect_s"):
            data_ids = self.collect(seed, plan)
        expected_total = self.memory.stats().total
        if f"{prefix}/memory" not in self.ledger:
            self.ledger.finish(f"{prefix}/memory", {**self._memory_facts(), "seed": seed})
        if BASE in self.config.steer:  # the site's demonstrations and attempts are stored by now
            with self._timed(f"{prefix}/evaluate_{steered(BASE)}_s"):
                self.evaluate(seed, steered(BASE), adapter_id=None)
        for model in self.config.adapted_models:
            adapter_id = self.adapt(seed, model, data_ids, expected_total)
            if adapter_id is None:
                continue
            self.inference.activate_adapter(adapter_id)
            try:
                with self._timed(f"{prefix}/evaluate_{model}_s"):
                    self.evaluate(seed, model, adapter_id)
                if model in self.config.steer:
                    with self._timed(f"{prefix}/evaluate_{steered(model)}_s"):
                        self.evaluate(seed, steered(model), adapter_id)
            finally:
                self.inference.deactivate_adapter()
        with self._timed(f"{prefix}/retrieval_s"):
            self.measure_retrieval(seed, plan)
        self.cleanup(seed)

    def _cleanup_prefix(self, prefix: str) -> None:
        key = prefix + "cleanup"
        if key not in self.ledger:
            self.ledger.finish(key, {"deleted": self._delete_stored(prefix, ("demo", "attempt", "takeover"))})

    # --- step 1 / 3: evaluation ------------------------------------------------------------------------
    def evaluate(self, seed: int, model: str, adapter_id: str | None) -> None:
        plan = SeedPlan(seed, self.config.seed_plan)
        for split in self.config.eval_splits(model):
            for episode in range(self.config.eval_count(split)):
                for task_index, task in enumerate(self.config.tasks):
                    key = f"s{seed}/eval/{model}/{split}/{task}/{episode}"
                    self._evaluate_one(
                        key,
                        seed,
                        model,
                        adapter_id,
                        split,
                        task,
                        episode,
                        plan.evaluation(split, task_index, episode),
                    )

    def _serve(self, adapter_id: str | None) -> str | None:
        """Makes `adapter_id` (None: the base policy) serve; returns it."""
        if adapter_id is None:
            self.inference.deactivate_adapter()
        else:
            self.inference.activate_adapter(adapter_id)
        return adapter_id

    def _unstored_rollout(
        self,
        key: str,
        task: str,
        domain: str,
        env_seed: int,
        adapter_id: str | None,
        record_frames: bool = False,
        steer: bool | None = False,
    ) -> EpisodeRecord:
        """An episode the memory keeps nothing of. Every chunk must come from one adapter: `adapter_id`
        under global routing; under routing, whichever the episode was routed to (`adapter_id` or the
        base), never changing midway."""
        global_routing = self.config.routing == "global"
        record = rollout(
            self.inference,
            self.pool,
            task,
            domain,
            env_seed,
            self.episode_id(key),
            self.config.replan_every,
            store=False,
            record_frames=record_frames,
            site=TARGET_DOMAIN if global_routing else None,
            steer=steer,
        )
        served = set(record.adapter_ids)
        allowed = {adapter_id} if global_routing else {adapter_id, None}
        if len(served) != 1 or not served <= allowed:
            raise ExperimentError(
                f"{key}: expected every chunk from one of {sorted(map(str, allowed))}, the service answered "
                f"with {sorted(map(str, served))}"
            )
        return record

    def _steer(self, steered_arm: bool) -> bool | None:
        """What an evaluation asks of steering: a steered arm `true`, or nothing under `auto` (the
        service decides from the site's outcomes); every other evaluation `false`."""
        if not steered_arm:
            return False
        return None if self.config.steering_mode == "auto" else True

    @staticmethod
    def _route_facts(record: EpisodeRecord) -> dict[str, Any]:
        site, how = record.routes[0] if record.routes else (None, None)
        return {
            "served_adapter_id": record.adapter_ids[0] if record.adapter_ids else None,
            "route_site": site,
            "route": how,
        }

    def _evaluate_one(
        self,
        key: str,
        seed: int,
        model: str,
        adapter_id: str | None,
        split: Split,
        task: str,
        episode: int,
        env_seed: int,
    ) -> None:
        if key in self.ledger:
            self.progress(f"skip {key}")
            return
        domain = domain_of(task, split)
        video_path = self._video_path(seed, model, split, task, episode)
        record = self._unstored_rollout(
            key,
            task,
            domain,
            env_seed,
            adapter_id,
            record_frames=video_path is not None or self.rollouts is not None,
            steer=self._steer(model.endswith(STEERED)),
        )
        if self.rollouts is not None:
            self._keep_rollout(key, model, record, env_seed)
        video = None
        if video_path is not None and record.frames:
            from expres.clients.sim import write_video  # MuJoCo's video helpers, only when one is kept

            video = str(Path(write_video(record.frames, video_path)).relative_to(self.run_dir))
        summary = record.summary()
        self.ledger.finish(
            key,
            {
                "seed": seed,
                "model": model,
                "split": split,
                "task": task,
                "domain": domain,
                "env_seed": env_seed,
                "episode": episode,
                "success": summary["success"],
                "steps": summary["steps"],
                "queries": summary["queries"],
                "mean_act_ms": summary["mean_act_ms"],
                "wall_time_s": summary["wall_time_s"],
                "adapter_id": adapter_id,
                **self._route_facts(record),
                "steered_queries": record.steered_queries,
                "video": video,
            },
        )
        self.progress(f"{model} {split} {task}: {'success' if record.success else 'failure'}")

    def _keep_rollout(self, key: str, model: str, record: EpisodeRecord, env_seed: int) -> None:
        """The episode into the run's rollout dataset, unless a resumed run wrote it before it crashed."""
        if self.rollouts.has_episode("episode_key", key) or not record.frames:
            return
        steps = record.steps
        from expres.clients.data.transfer import CAMERA_KEY

        self.rollouts.add_episode(
            {CAMERA_KEY: np.stack(record.frames[:steps])},
            record.executed_actions,
            record.instruction,
            states=None if record.states is None else np.stack(record.states[:steps]),
            success=record.success,
            expres_task=record.task,
            domain=record.domain or "",
            env_seed=env_seed,
            policy=model,
            episode_key=key,
        )

    def _video_path(self, seed: int, model: str, split: Split, task: str, episode: int) -> Path | None:
        wanted_models = {BASE, self.config.adapted_models[-1]} if self.config.adapted_models else {BASE}
        wanted_tasks = self.config.tasks[: self.config.videos]
        if (
            seed != 0
            or episode != 0
            or split != "in_distribution"
            or model not in wanted_models
            or task not in wanted_tasks
        ):
            return None
        return self.run_dir / "videos" / f"s{seed}-{model.replace('=', '-')}-{task}.mp4"

    # --- step 2: data ----------------------------------------------------------------------------------
    def collect(self, seed: int, plan: SeedPlan) -> list[str]:
        """Target demonstrations and the base robot's attempts; returns their episode ids."""
        ids: list[str] = []
        for task_index, episode in demo_assignment(self.config.counts.target_demos, len(self.config.tasks)):
            task = self.config.tasks[task_index]
            data = self._demo(
                f"s{seed}/demo/{task}/{episode}", task, TARGET_DOMAIN, plan.target_demo(task_index, episode)
            )
            if data["success"]:
                ids.append(data["episode_id"])
        for episode in range(self.config.counts.attempts_per_task):
            for task_index, task in enumerate(self.config.tasks):
                key = f"s{seed}/attempt/{task}/{episode}"
                data = self._stored_rollout(
                    key, seed, task, TARGET_DOMAIN, plan.attempt(task_index, episode), operator=True
                )
                ids.append(data["episode_id"])
                taken_over = self.ledger.get(takeover_key(key))
                if taken_over is not None and taken_over.get("success"):
                    ids.append(taken_over["episode_id"])
        return ids

    def _demo(self, key: str, task: str, domain: str, env_seed: int) -> dict[str, Any]:
        done = self.ledger.get(key)
        if done is not None:
            self.progress(f"skip {key}")
            return done
        episode_id = self._begin(key)
        result = post_demonstration(
            self.inference, self.pool, task, domain, env_seed, episode_id, self.config.demo_frame_every
        )
        if not result.success:
            self.notes.append(
                f"{key}: the scripted expert failed on {DEMO_RETRIES} seeds; demonstration skipped"
            )
        self.progress(f"demonstration {domain} {task}")
        return self.ledger.finish(key, result.to_dict())

    def _stored_rollout(
        self,
        key: str,
        seed: int,
        task: str,
        domain: str,
        env_seed: int,
        extra: dict[str, Any] | None = None,
        operator: bool = False,
    ) -> dict[str, Any]:
        """A robot's episode at the site, its outcome reported. `operator`: one of the site's attempts,
        which the run's operator (`takeover_after`, `takeover_drift`) watches and takes over."""
        done = self.ledger.get(key)
        if done is not None:
            self.progress(f"skip {key}")
            self._drop_lost_takeover(key)
            return done
        watched = operator and self.config.operator
        takeover_after = self.config.takeover_after if watched else None
        drift = self.config.takeover_drift if watched else None
        episode_id = self._begin(key)
        record = rollout(
            self.inference,
            self.pool,
            task,
            domain,
            env_seed,
            episode_id,
            self.config.replan_every,
            store=True,
            site=TARGET_DOMAIN if self.config.routing == "global" else None,
            steer=False,  # the site's data is the same whichever arms are steered
            max_steps=takeover_after,
            intervene=None if drift is None else DriftWatch(drift),
        )
        answer = record.report
        if answer is not None and answer.adaptation_job_id is not None:
            # Only a service started elsewhere adapts on its own; the runner decides every adaptation.
            self.inference.cancel_adaptation(answer.adaptation_job_id)
            self.notes.append(
                f"{key}: cancelled automatic adaptation {answer.adaptation_job_id} (trigger is on)"
            )
        self.progress(f"attempt {domain} {task}: {'success' if record.success else 'failure'}")
        finished = self.ledger.finish(
            key,
            {
                "seed": seed,
                "task": task,
                "domain": domain,
                "env_seed": env_seed,
                "episode_id": episode_id,
                "success": record.success,
                "steps": record.steps,
                "experiences": len(answer.experience_ids) if answer is not None else 0,
                "served_adapter_id": record.adapter_ids[0] if record.adapter_ids else None,
                "taken_over": watched
                and not record.success
                and (record.intervened or record.steps == takeover_after),
                "intervened": record.intervened,
                **(extra or {}),
            },
        )
        if finished["taken_over"]:
            self._takeover(takeover_key(key), seed, task, domain, env_seed, episode_id, extra)
        return finished

    def _takeover(
        self,
        key: str,
        seed: int,
        task: str,
        domain: str,
        env_seed: int,
        attempt_episode_id: str,
        extra: dict[str, Any] | None,
    ) -> None:
        """The operator drives on from where the robot's attempt stopped (the env still stands there);
        a completed takeover is stored as a demonstration of its own."""
        episode_id = self._begin(key)
        result = post_takeover(
            self.inference, self.pool, task, domain, env_seed, episode_id, self.config.demo_frame_every
        )
        self.progress(f"takeover {domain} {task}: {'success' if result.success else 'failure'}")
        self.ledger.finish(
            key,
            {
                **result.to_dict(),
                "seed": seed,
                "attempt_episode_id": attempt_episode_id,
                **{k: v for k, v in (extra or {}).items() if k in ("cycle", "online")},
            },
        )

    def _drop_lost_takeover(self, attempt_key: str) -> None:
        """A run stopped between an attempt and its takeover: the state the operator would drive on from
        is gone, so whatever the takeover stored is deleted and it is recorded as not done."""
        key = takeover_key(attempt_key)
        interrupted = self.ledger.interrupted(key)
        if interrupted is None:
            return
        self._forget(interrupted["episode_id"])
        self.notes.append(f"{key}: the run stopped during the operator's takeover; dropped")
        self.ledger.finish(key, {"episode_id": interrupted["episode_id"], "success": False, "lost": True})

    def _begin(self, key: str) -> str:
        """A fresh episode id for a unit with side effects; what an interrupted try stored is deleted."""
        interrupted = self.ledger.interrupted(key)
        attempt = 0
        if interrupted is not None:
            self._forget(interrupted["episode_id"])
            attempt = int(interrupted.get("attempt", 0)) + 1
        episode_id = self.episode_id(key) + (f"-r{attempt}" if attempt else "")
        self.ledger.start(key, episode_id=episode_id, attempt=attempt)
        return episode_id

    # --- step 3: adaptation ----------------------------------------------------------------------------
    def adapt(self, seed: int, model: str, episode_ids: list[str], expected_total: int) -> str | None:
        key = f"s{seed}/adapt/{model}"
        done = self.ledger.get(key)
        if done is not None:
            self.progress(f"skip {key}")
            return done.get("adapter_id")
        total = self.memory.stats().total
        if total != expected_total:
            raise ExperimentError(
                f"{key}: memory holds {total} experiences, {expected_total} when the data was collected; "
                "every method must adapt from the same memory"
            )
        method, overrides = self.config.adaptation_of(model)
        started = time.monotonic()
        job = self._resume_job(key)
        if job is None:
            job = self.inference.create_adaptation(
                method=method,
                preset=self.config.adaptation_preset,
                overrides=overrides,
                episode_ids=episode_ids,
                activate=False,
                exclusive=True,
            )
            self.ledger.start(key, job_id=job.id)
        self.progress(f"adapting {model} (job {job.id})")
        job = self.inference.wait_for_adaptation(job.id, timeout=self.config.adaptation_timeout_s)
        metrics = job.metrics or {}
        gate = job.gate or {}
        result = {
            "seed": seed,
            "model": model,
            "method": method,
            "overrides": overrides,
            "job_id": job.id,
            "state": job.state,
            "adapter_id": job.adapter_id if job.state == "succeeded" else None,
            "error": job.error,
            "wall_time_s": json_number(metrics.get("wall_time_s")),
            "client_wall_time_s": round(time.monotonic() - started, 3),
            "triplet_fraction": json_number(metrics.get("triplet_fraction")),
            "train_examples": json_number(metrics.get("anchors", metrics.get("train_examples"))),
            "gate_passed": gate.get("passed"),
            "gate": json_scalars(gate),
            "metrics": json_scalars(metrics),
            "episodes": len(episode_ids),
        }
        if result["adapter_id"] is None:
            self.notes.append(f"{key}: adaptation {job.state}: {job.error}; not evaluated")
        return self.ledger.finish(key, result)["adapter_id"]

    def _resume_job(self, key: str) -> Any:
        interrupted = self.ledger.interrupted(key)
        if interrupted is None:
            return None
        from expres.clients.sdk import NotFound

        try:
            job = self.inference.get_adaptation(interrupted["job_id"])
        except NotFound:
            return None
        return job if job.state in ("queued", "running", "succeeded") else None

    # --- measurements and cleanup ----------------------------------------------------------------------
    def measure_retrieval(self, seed: int, plan: SeedPlan) -> None:
        key = f"s{seed}/retrieval"
        if key in self.ledger:
            for _ in range(len(self.config.tasks) * self.config.counts.retrieval_probes_per_task + 1):
                self.progress(f"skip {key}")
            return
        probe_ids = []
        for task_index, task in enumerate(self.config.tasks):
            for episode in range(self.config.counts.retrieval_probes_per_task):
                data = self._stored_rollout(
                    f"s{seed}/probe/{task}/{episode}",
                    seed,
                    task,
                    domain_of(task, "ood"),
                    plan.probe(task_index, episode),
                )
                probe_ids.append(data["episode_id"])
        encoder_id = self.memory.stats().encoder_id
        contents = [c for c in buffer_contents(self.memory) if c.episode_id not in set(probe_ids)]
        attempt_ids = [data["episode_id"] for _, data in self.ledger.items(f"s{seed}/attempt/")]
        rng = np.random.default_rng(seed)
        measured = [
            {
                "seed": seed,
                "split": "in_distribution",
                **measure(self.memory, encoder_id, attempt_ids, contents, rng),
            },
            {"seed": seed, "split": "ood", **measure(self.memory, encoder_id, probe_ids, contents, rng)},
        ]
        self.progress("retrieval quality measured")
        self.ledger.finish(key, {"measurements": measured})

    def cleanup(self, seed: int) -> None:
        """Deletes the seed's demonstrations, attempts and probes: the memory is back to step 0."""
        key = f"s{seed}/cleanup"
        if key in self.ledger:
            self.progress(f"skip {key}")
            return
        deleted = self._delete_stored(f"s{seed}/", ("demo", "attempt", "takeover", "probe"))
        self.ledger.finish(key, {"deleted": deleted, "memory_total_after": self.memory.stats().total})
        self.progress(f"seed {seed} cleaned up")

    def _delete_stored(self, prefix: str, kinds: tuple[str, ...]) -> int:
        """Deletes the episodes of the units under `prefix` whose key names one of `kinds`."""
        deleted = 0
        for unit, data in self.ledger.items(prefix):
            if any(f"/{kind}/" in unit for kind in kinds):
                deleted += self._forget(data["episode_id"])
        return deleted

    def _forget(self, episode_id: str) -> int:
        """Deletes what the memory holds of an episode; one that stored nothing (a takeover the
        operator did not complete, a unit cut off before its first write) is no error."""
        from expres.clients.sdk import NotFound

        try:
            return int(self.memory.delete_episode(episode_id).deleted)
        except NotFound:
            return 0

    def _memory_facts(self) -> dict[str, Any]:
        stats = self.memory.stats()
        return {
            "total": stats.total,
            "archived": stats.archived,
            "cycle": stats.cycle,
            "buffers": {name: b.count for name, b in stats.buffers.items()},
            "capacity": {name: b.capacity for name, b in stats.buffers.items()},
            "bytes_per_experience": stats.bytes_per_experience,
            "raw_bytes_per_experience": stats.raw_bytes_per_experience,
            "compression_ratio": stats.compression_ratio,
            "embedding_compression_ratio": stats.embedding_compression_ratio,
            "embedding_dim": stats.embedding_dim,
            "embedding_dtype": stats.embedding_dtype,
        }

    def _timed(self, name: str) -> _Timer:
        return _Timer(self.timings, name)


def takeover_key(attempt_key: str) -> str:
    """The unit of the operator's takeover of an attempt: `.../attempt/T/E` -> `.../takeover/T/E`."""
    return attempt_key.replace("/attempt/", "/takeover/")


class _Timer:
    def __init__(self, sink: dict[str, float], name: str) -> None:
        self.sink, self.name = sink, name

    def __enter__(self) -> None:
        self.started = time.monotonic()

    def __exit__(self, *_: object) -> None:
        self.sink[self.name] = round(self.sink.get(self.name, 0.0) + time.monotonic() - self.started, 2)
