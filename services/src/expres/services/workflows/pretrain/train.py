"""`expres pretrain`: demonstrations -> stage A (end to end) -> stage B (frozen encoder) -> [DAgger].

Stage A trains encoder, trunk and an auxiliary object-position head on strongly augmented frames.
Stage B freezes the encoder (as deployment does), caches embeddings of augmented copies of every frame
and trains the trunk on them, which is cheap and is exactly the input adaptation will see. DAgger rounds
roll the current policy out, have the expert label the states it reached, and train on those too.
Every evaluation point saves a checkpoint; the best one by closed-loop success is the result.
"""

from __future__ import annotations

import copy
import json
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from expres.services.policy.action_tokenizer import ActionTokenizer
from expres.services.policy.augment import augment
from expres.services.policy.checkpoint import load_checkpoint, save_checkpoint, shipped_adaptation_defaults
from expres.services.policy.config import PolicyConfig, TrunkConfig
from expres.services.policy.encoder import to_unit_float
from expres.services.policy.language import shared_instruction_encoder
from expres.services.policy.model import ActionSpace, VLAModel
from expres.services.policy.normalization import ActionNormalizer, StateNormalizer
from expres.services.policy.trunk import bc_loss
from expres.services.workflows.pretrain.config import PretrainConfig
from expres.services.workflows.pretrain.data import EpisodeJob, FrameDataset, collect


class ObjectPositionHead(nn.Module):
    """Auxiliary, pre-training only: object positions (normalised) from the embedding."""

    def __init__(self, embed_dim: int, n_objects: int) -> None:
        super().__init__()
        self.n_objects = n_objects
        self.net = nn.Sequential(nn.Linear(embed_dim, 256), nn.GELU(), nn.Linear(256, n_objects * 3))

    def forward(self, embeddings: torch.Tensor) -> torch.Tensor:
        # The embedding is unit norm; rescale like the trunk does so the head trains at the same lr.
        return self.net(embeddings * math.sqrt(embeddings.shape[-1])).view(-1, self.n_objects, 3)


@dataclass
class TrainingLog:
    started: float = field(default_factory=time.perf_counter)
    losses: list[dict[str, Any]] = field(default_factory=list)  # stage, step, wall_s, loss, bc, aux
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def wall(self) -> float:
        return time.perf_counter() - self.started


@dataclass
class PreparedData:
    dataset: FrameDataset
    action_space: ActionSpace
    target_bins: torch.Tensor  # (N, H, A) int64
    states: torch.Tensor  # (N, S) normalised
    instruction_vectors: torch.Tensor  # (n_tasks, 384)
    objects: torch.Tensor  # (N, n_max, 3) normalised
    object_mask: torch.Tensor  # (N, n_max)
    object_mean: np.ndarray
    object_std: np.ndarray


def episode_jobs(config: PretrainConfig, tasks: list[str]) -> list[EpisodeJob]:
    jobs = []
    for task in tasks:
        jobs += [
            EpisodeJob(task, config.domain, seed, camera=config.camera)
            for seed in range(config.clean_episodes_per_task)
        ]
        start = config.clean_episodes_per_task
        jobs += [
            EpisodeJob(task, config.domain, start + i, noise=config.noise, camera=config.camera)
            for i in range(config.noisy_episodes_per_task)
        ]
    return jobs


def prepare(
    dataset: FrameDataset, architecture: PolicyConfig, action_space: ActionSpace | None = None
) -> PreparedData:
    """Fit the statistics (unless given: DAgger rounds keep the first round's) and build the targets."""
    if action_space is None:
        per_step = dataset.chunks[:, 0, :]
        action_space = ActionSpace(
            ActionNormalizer.fit(per_step, architecture.action.gripper_index),
            ActionTokenizer(architecture.action.n_bins),
            StateNormalizer.fit(dataset.states),
        )
    assert action_space.state_normalizer is not None
    valid = dataset.object_mask
    positions = dataset.objects[valid]
    mean, std = positions.mean(0), np.maximum(positions.std(0), 1e-3)
    objects = np.where(valid[..., None], (dataset.objects - mean) / std, 0.0).astype(np.float32)
    instruction_vectors = shared_instruction_encoder().encode(dataset.instructions)
    return PreparedData(
        dataset=dataset,
        action_space=action_space,
        target_bins=torch.from_numpy(action_space.target_bins(dataset.chunks)),
        states=torch.from_numpy(action_space.state_normalizer.normalize(dataset.states)),
        instruction_vectors=torch.from_numpy(instruction_vectors),
        objects=torch.from_numpy(objects),
        object_mask=torch.from_numpy(valid),
        object_mean=mean,
        object_std=std,
    )


class Pretrainer:
    def __init__(
        self, config: PretrainConfig, out_dir: Path, progress: Callable[[str, int, int], None] | None = None
    ):
        self.config = config.validate()
        self.out_dir = Path(out_dir)
        self.progress = progress or (lambda stage, done, total: None)
        self.log = TrainingLog()
        self.generator = torch.Generator().manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.best: dict[str, Any] | None = None

    # --- pipeline ------------------------------------------------------------------------------------
    def run(self, demonstrations: Path | None = None, init: Path | None = None) -> dict[str, Any]:
        """The whole pipeline; `demonstrations` reuses a dataset saved by an earlier run, `init` starts
        from an earlier checkpoint (its weights and statistics) instead of from scratch."""
        from expres.clients.sim.tasks import task_names

        torch.manual_seed(self.config.seed)
        tasks = list(self.config.tasks) or list(task_names())
        self.tasks = tasks
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if demonstrations is not None:
            dataset = FrameDataset.load(demonstrations)
            if (
                dataset.tasks != tasks
                or dataset.frames.shape[-1] != self.config.architecture.encoder.image_size
            ):
                raise ValueError(
                    f"{demonstrations} holds tasks {dataset.tasks} at {dataset.frames.shape[-1]} px; this run needs "
                    f"{tasks} at {self.config.architecture.encoder.image_size} px"
                )
            self.log.notes.append(
                f"reused {demonstrations}: {len(dataset.episodes)} episodes, {len(dataset)} frames"
            )
        else:
            dataset = self._collect(episode_jobs(self.config, tasks), "collect")
            dataset.save(self.out_dir / "demonstrations.npz")
            self.log.notes.append(
                f"collected {len(dataset.episodes)} episodes, {len(dataset)} frames in {self.log.wall():.0f} s"
            )
        if init is not None:
            start = load_checkpoint(init)
            model, architecture = start.model, start.config
            model.requires_grad_(True)
            data = prepare(dataset, architecture, start.action_space)
            self.log.notes.append(f"initialised from {init} ({start.checkpoint_id})")
        else:
            architecture = _with_state_dim(self.config.architecture, dataset.states.shape[1])
            model = VLAModel(architecture)
            data = prepare(dataset, architecture)
        aux = ObjectPositionHead(architecture.encoder.embed_dim, dataset.objects.shape[1])
        self.train_end_to_end(
            model, aux, data, self.config.steps, "stage_a", minutes=self.config.stage_a_minutes
        )
        self.train_frozen(model, data, "stage_b", minutes=self.config.stage_b_minutes)
        for round_index in range(self.config.dagger_rounds):
            dagger = self._dagger_data(round_index)
            data = prepare(FrameDataset.concatenate([data.dataset, dagger]), architecture, data.action_space)
            self.train_end_to_end(
                model,
                aux,
                data,
                self.config.dagger_steps,
                f"dagger_{round_index + 1}",
                minutes=self.config.dagger_minutes,
            )
            self.train_frozen(
                model, data, f"dagger_{round_index + 1}_frozen", minutes=self.config.stage_b_minutes
            )
        return self._finish()

    def _collect(self, jobs: list[EpisodeJob], stage: str) -> FrameDataset:
        architecture = self.config.architecture
        return collect(
            jobs,
            self.tasks,
            architecture.encoder.image_size,
            architecture.action.chunk_size,
            workers=self.config.workers,
            progress=lambda done, total: self.progress(stage, done, total),
        )

    # --- stage A: end to end ------------------------------------------------------------------------
    def train_end_to_end(
        self,
        model: VLAModel,
        aux: ObjectPositionHead,
        data: PreparedData,
        steps: int,
        stage: str,
        evaluate: bool = True,
        minutes: float | None = None,
    ) -> None:
        config = self.config
        model.train().requires_grad_(True)
        parameters = [*model.parameters(), *aux.parameters()]
        optimizer = torch.optim.AdamW(parameters, lr=config.learning_rate, weight_decay=config.weight_decay)
        n = len(data.dataset)
        clock = StageClock(steps, minutes)
        midpoint_done = False
        for step in range(steps):
            if clock.done(step) or self._out_of_time(stage, step):
                break
            _set_lr(optimizer, config.learning_rate, step, clock.fraction(step), config.warmup_steps)
            index = torch.from_numpy(self.rng.integers(0, n, size=config.batch_size))
            pixels = augment(
                to_unit_float(torch.from_numpy(data.dataset.frames[index.numpy()])),
                config.augment,
                self.generator,
            )
            embeddings = model.encoder(pixels)
            logits, _ = model.trunk(*self._trunk_inputs(data, index, embeddings))
            bc = bc_loss(logits, data.target_bins[index])
            predicted = aux(embeddings)
            mask = data.object_mask[index]
            aux_loss = F.mse_loss(predicted[mask], data.objects[index][mask])
            loss = bc + config.aux_weight * aux_loss
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(parameters, 1.0)
            optimizer.step()
            self._record(stage, step, loss, bc, aux_loss)
            self.progress(stage, step + 1, steps)
            if evaluate and config.midpoint_eval and not midpoint_done and clock.fraction(step + 1) >= 0.5:
                midpoint_done = True
                eval_started = time.perf_counter()
                self._evaluate(model, data, f"{stage}@{step + 1}")
                clock.exclude(time.perf_counter() - eval_started)
        if evaluate:
            self._evaluate(model, data, stage)

    def _trunk_inputs(
        self, data: PreparedData, index: torch.Tensor, embeddings: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        task = torch.from_numpy(data.dataset.task_index[index.numpy()])
        present = torch.rand(len(index), generator=self.generator) >= self.config.state_dropout
        return embeddings, data.instruction_vectors[task], data.states[index], present

    # --- stage B: frozen encoder, cached embeddings ----------------------------------------------------
    def train_frozen(
        self,
        model: VLAModel,
        data: PreparedData,
        stage: str,
        evaluate: bool = True,
        minutes: float | None = None,
    ) -> None:
        config = self.config
        if config.frozen_steps == 0 or self._out_of_time(stage, 0):
            return
        model.encoder.eval().requires_grad_(False)
        cache = self._embedding_cache(model, data)
        copies = cache.shape[0] // len(data.dataset)
        trunk = model.trunk.train()
        optimizer = torch.optim.AdamW(
            trunk.parameters(), lr=config.frozen_learning_rate, weight_decay=config.weight_decay
        )
        n = len(data.dataset)
        clock = StageClock(config.frozen_steps, minutes)
        for step in range(config.frozen_steps):
            if clock.done(step) or self._out_of_time(stage, step):
                break
            _set_lr(optimizer, config.frozen_learning_rate, step, clock.fraction(step), config.warmup_steps)
            index = torch.from_numpy(self.rng.integers(0, n, size=config.frozen_batch_size))
            copy_index = torch.from_numpy(self.rng.integers(0, copies, size=config.frozen_batch_size))
            embeddings = cache[copy_index * n + index].float()
            logits, _ = trunk(*self._trunk_inputs(data, index, embeddings))
            loss = bc_loss(logits, data.target_bins[index])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trunk.parameters(), 1.0)
            optimizer.step()
            self._record(stage, step, loss, loss, None)
            self.progress(stage, step + 1, config.frozen_steps)
        if evaluate:
            self._evaluate(model, data, stage)

    def _embedding_cache(self, model: VLAModel, data: PreparedData) -> torch.Tensor:
        """(copies * N, 1024) fp16: copy 0 is the clean frame, the others augmented."""
        frames = data.dataset.frames
        n = len(frames)
        copies = 1 + self.config.frozen_augmentations
        cache = torch.empty((copies * n, model.config.encoder.embed_dim), dtype=torch.float16)
        total = copies * n
        with torch.inference_mode():
            for c in range(copies):
                for start in range(0, n, 256):
                    pixels = to_unit_float(torch.from_numpy(frames[start : start + 256]))
                    if c > 0:
                        pixels = augment(pixels, self.config.augment, self.generator)
                    cache[c * n + start : c * n + start + len(pixels)] = model.encoder(pixels).half()
                    self.progress("embed_cache", c * n + start + len(pixels), total)
        return cache

    # --- DAgger --------------------------------------------------------------------------------------
    def _dagger_data(self, round_index: int) -> FrameDataset:
        assert self.best is not None
        first_seed = self.config.clean_episodes_per_task + self.config.noisy_episodes_per_task
        first_seed += round_index * self.config.dagger_episodes_per_task
        jobs = [
            EpisodeJob(
                task,
                self.config.domain,
                first_seed + i,
                policy_dir=str(self.best["path"]),
                execute_steps=self.config.execute_steps,
                camera=self.config.camera,
            )
            for task in self.tasks
            for i in range(self.config.dagger_episodes_per_task)
        ]
        return self._collect(jobs, f"dagger_{round_index + 1}_collect")

    # --- bookkeeping ---------------------------------------------------------------------------------
    def _record(
        self, stage: str, step: int, loss: torch.Tensor, bc: torch.Tensor, aux: torch.Tensor | None
    ) -> None:
        if step % 25 == 0:
            self.log.losses.append(
                {
                    "stage": stage,
                    "step": step,
                    "wall_s": self.log.wall(),
                    "loss": float(loss.item()),
                    "bc": float(bc.item()),
                    "aux": float(aux.item()) if aux is not None else float("nan"),
                }
            )

    def _out_of_time(self, stage: str, step: int) -> bool:
        if self.log.wall() < self.config.max_minutes * 60:
            return False
        note = f"{stage} stopped at step {step}: max_minutes={self.config.max_minutes} reached"
        if note not in self.log.notes:
            self.log.notes.append(note)
        return True

    def _evaluate(self, model: VLAModel, data: PreparedData, label: str) -> None:
        from expres.services.workflows.evaluation import evaluate

        path = self.out_dir / "checkpoints" / label.replace("@", "_")
        snapshot = copy.deepcopy(model).eval()
        provenance = self._provenance(label)
        checkpoint = save_checkpoint(
            path,
            snapshot,
            data.action_space,
            provenance,
            self.config.execute_steps,
            _state_layout(),
            shipped_adaptation_defaults(),
        )
        model.train()
        train_wall = self.log.wall()
        summary = evaluate(
            self.tasks,
            self.config.domain,
            self.config.eval_episodes,
            checkpoint=path,
            workers=self.config.workers,
            progress=lambda done, total: self.progress(f"eval {label}", done, total),
        )
        point = {
            "label": label,
            "train_wall_s": train_wall,
            "checkpoint": str(path),
            "checkpoint_id": checkpoint.checkpoint_id,
            "success_rate": summary["overall"]["success_rate"],
            "per_task": {t: v["success_rate"] for t, v in summary["results"].items()},
        }
        self.log.evaluations.append(point)
        if self.best is None or point["success_rate"] >= self.best["success_rate"]:
            self.best = {**point, "path": path}

    def _provenance(self, label: str) -> dict[str, Any]:
        return {
            "status": "pre-trained",
            "command": "expres pretrain",
            "stage": label,
            "data": {
                "domain": self.config.domain,
                "tasks": self.tasks,
                "clean_episode_seeds": [0, self.config.clean_episodes_per_task],
                "noisy_episode_seeds": [
                    self.config.clean_episodes_per_task,
                    self.config.clean_episodes_per_task + self.config.noisy_episodes_per_task,
                ],
                "noise": self.config.noise,
                "camera_randomization": asdict(self.config.camera),
                "dagger_rounds": self.config.dagger_rounds,
            },
            "seed": self.config.seed,
            "wall_time_s": round(self.log.wall(), 1),
            "config": _jsonable(self.config.to_dict()),
        }

    def _finish(self) -> dict[str, Any]:
        assert self.best is not None
        final = self.out_dir / "checkpoint"
        if final.exists():
            shutil.rmtree(final)
        shutil.copytree(self.best["path"], final)
        report = {
            "best": {k: (str(v) if isinstance(v, Path) else v) for k, v in self.best.items()},
            "checkpoint": str(final),
            "wall_time_s": self.log.wall(),
            "losses": self.log.losses,
            "evaluations": self.log.evaluations,
            "notes": self.log.notes,
            "config": _jsonable(self.config.to_dict()),
        }
        (self.out_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        from expres.services.workflows.pretrain.report import write_report

        write_report(self.out_dir, report)
        return report


class StageClock:
    """How far a stage is through its budget: steps, or wall minutes when given (whichever ends first).

    A time budget makes the cosine schedule end on time on a shared machine whose speed is unknown;
    time spent in evaluations inside the stage is not counted.
    """

    def __init__(self, steps: int, minutes: float | None) -> None:
        self.steps = max(steps, 1)
        self.seconds = minutes * 60 if minutes else None
        self.started = time.perf_counter()
        self.excluded = 0.0

    def fraction(self, step: int) -> float:
        by_steps = step / self.steps
        if self.seconds is None:
            return by_steps
        return max(by_steps, (time.perf_counter() - self.started - self.excluded) / self.seconds)

    def done(self, step: int) -> bool:
        return self.fraction(step) >= 1.0

    def exclude(self, seconds: float) -> None:
        self.excluded += seconds


def _set_lr(optimizer: torch.optim.Optimizer, peak: float, step: int, fraction: float, warmup: int) -> None:
    if step < warmup:
        lr = peak * (step + 1) / warmup
    else:
        lr = peak * 0.5 * (1 + math.cos(math.pi * min(fraction, 1.0)))
    for group in optimizer.param_groups:
        group["lr"] = lr


def _with_state_dim(architecture: PolicyConfig, state_dim: int) -> PolicyConfig:
    trunk = TrunkConfig(**{**architecture.trunk.__dict__, "state_dim": state_dim})
    return PolicyConfig(encoder=architecture.encoder, trunk=trunk, action=architecture.action)


def _state_layout() -> list[str]:
    from expres.clients.sim.env import STATE_LAYOUT

    return [f"{name}:{part.start}:{part.stop}" for name, part in STATE_LAYOUT.items()]


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=list))
