"""Pre-training data: scripted-expert episodes from the simulator, on both cores, as flat frame arrays.

Each frame keeps the encoder-sized image (resized through the same function `embed` uses), the proprio
state, the chunk of the next H clean expert labels, and the simulator's object positions (the auxiliary
target that teaches the frozen encoder where things are). Episodes may be driven with executed-motion
noise (DART: labels stay clean, the states visited include recoveries) or by a learning policy
(DAgger: the expert labels the states the policy reaches).
"""

from __future__ import annotations

import multiprocessing
import os
import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from expres.clients.sim.domains import CameraRandomization, load_domain
from expres.schemas.defaults import EXECUTE_STEPS

CAMERA_SIZE = 224  # the deployment camera; frames are rendered at this size and resized like at serving


@dataclass(frozen=True)
class EpisodeJob:
    task: str
    domain: str
    seed: int
    noise: float = 0.0
    policy_dir: str | None = None  # drive with this checkpoint (DAgger) instead of the expert
    execute_steps: int = EXECUTE_STEPS
    camera: CameraRandomization = CameraRandomization()  # the episode's camera pose, drawn from its seed


@dataclass
class FrameDataset:
    frames: np.ndarray  # (N, 3, S, S) uint8
    states: np.ndarray  # (N, D) float32
    chunks: np.ndarray  # (N, H, 7) float32 clean expert labels from this step onward
    objects: np.ndarray  # (N, n_max, 3) float32 object positions (zero-padded)
    object_mask: np.ndarray  # (N, n_max) bool
    task_index: np.ndarray  # (N,) int64 into `tasks`
    episode_index: np.ndarray  # (N,) int64 into `episodes`
    tasks: list[str]
    instructions: list[str]  # by task index
    episodes: list[dict[str, Any]]  # per episode: task, seed, noise, driver, success, steps

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def save(self, path: Path) -> None:
        np.savez(
            path,
            frames=self.frames,
            states=self.states,
            chunks=self.chunks,
            objects=self.objects,
            object_mask=self.object_mask,
            task_index=self.task_index,
            episode_index=self.episode_index,
            meta=np.array(
                repr({"tasks": self.tasks, "instructions": self.instructions, "episodes": self.episodes})
            ),
        )

    @classmethod
    def load(cls, path: Path) -> FrameDataset:
        import ast

        with np.load(path) as data:
            meta = ast.literal_eval(str(data["meta"]))
            arrays = {k: data[k] for k in data.files if k != "meta"}
        return cls(**arrays, **meta)

    @classmethod
    def concatenate(cls, parts: Sequence[FrameDataset]) -> FrameDataset:
        if not parts:
            raise ValueError("nothing to concatenate")
        tasks = parts[0].tasks
        if any(p.tasks != tasks for p in parts):
            raise ValueError("datasets cover different task lists")
        n_max = max(p.objects.shape[1] for p in parts)
        offsets = np.cumsum([0] + [len(p.episodes) for p in parts])
        return cls(
            frames=np.concatenate([p.frames for p in parts]),
            states=np.concatenate([p.states for p in parts]),
            chunks=np.concatenate([p.chunks for p in parts]),
            objects=np.concatenate([_pad_objects(p.objects, n_max) for p in parts]),
            object_mask=np.concatenate([_pad_objects(p.object_mask, n_max) for p in parts]),
            task_index=np.concatenate([p.task_index for p in parts]),
            episode_index=np.concatenate([p.episode_index + o for p, o in zip(parts, offsets, strict=False)]),
            tasks=tasks,
            instructions=parts[0].instructions,
            episodes=[e for p in parts for e in p.episodes],
        )


def chunk_labels(actions: np.ndarray, chunk_size: int) -> np.ndarray:
    """(T, 7) per-step labels -> (T, H, 7): labels t..t+H-1, padded past the end with a hold.

    The hold is zero motion with the last gripper command: after success the episode ends, and a policy
    that keeps still there does nothing harmful.
    """
    t_steps, dim = actions.shape
    hold = np.zeros(dim, dtype=np.float32)
    hold[-1] = actions[-1, -1]
    padded = np.concatenate([actions, np.repeat(hold[None], chunk_size - 1, 0)])
    index = np.arange(t_steps)[:, None] + np.arange(chunk_size)[None, :]
    return padded[index].astype(np.float32)


# --- worker side ---------------------------------------------------------------------------------------
_worker_envs: dict[tuple[str, str], Any] = {}
_worker_policies: dict[str, Any] = {}


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)  # one core per worker; the pool uses both
    os.environ.setdefault("MUJOCO_GL", "egl")


def _run_job(args: tuple[EpisodeJob, int, int]) -> dict[str, Any]:
    import torch

    from expres.clients.sim.rollout import make_env, run_episode
    from expres.services.policy.encoder import resize_images

    job, encoder_size, chunk_size = args
    key = (job.task, job.domain)
    if key not in _worker_envs:
        _worker_envs[key] = make_env(task=job.task, domain=job.domain, image_size=CAMERA_SIZE)
    env = _worker_envs[key]
    # Every job sets its own pose, so a randomised episode never leaks its camera into the next one.
    rng = np.random.default_rng([job.seed, zlib.crc32(job.task.encode())])
    env.set_domain(job.camera.sample(load_domain(job.domain), rng))
    driver = _receding_horizon_driver(job) if job.policy_dir else None
    episode = (
        run_episode(env, job.seed, noise=job.noise)
        if driver is None
        else run_episode(env, job.seed, policy=driver)
    )
    images = np.stack(episode.images[:-1])
    with torch.inference_mode():
        frames = resize_images(torch.from_numpy(images), encoder_size).numpy()
    actions = np.stack(episode.actions).astype(np.float32)
    return {
        "frames": frames,
        "states": np.stack(episode.states).astype(np.float32),
        "chunks": chunk_labels(actions, chunk_size),
        "objects": np.stack(episode.object_positions).astype(np.float32),
        "instruction": env.task.instruction,
        "meta": {
            "task": job.task,
            "domain": job.domain,
            "seed": job.seed,
            "noise": job.noise,
            "driver": "policy" if job.policy_dir else "expert",
            "success": bool(episode.success),
            "steps": int(episode.steps),
            "camera": env.domain.camera.model_dump(),
        },
    }


def _receding_horizon_driver(
    job: EpisodeJob,
) -> Callable[[dict[str, np.ndarray], dict[str, Any]], np.ndarray]:
    """A callable for run_episode that queries the policy every `execute_steps` steps."""
    from expres.clients.runtime import receding_horizon
    from expres.services.policy.embedded import load_policy

    assert job.policy_dir is not None
    if job.policy_dir not in _worker_policies:
        _worker_policies.clear()  # a new DAgger round brings a new checkpoint
        _worker_policies[job.policy_dir] = load_policy(job.policy_dir)
    policy = _worker_policies[job.policy_dir]

    def chunk_of(obs: dict[str, np.ndarray], info: dict[str, Any]) -> np.ndarray:
        return policy.infer(
            {"image": obs["image"], "instruction": info["instruction"], "state": obs["state"]}
        )

    return receding_horizon(chunk_of, job.execute_steps)


# --- parent side ---------------------------------------------------------------------------------------
def collect(
    jobs: Sequence[EpisodeJob],
    tasks: Sequence[str],
    encoder_size: int,
    chunk_size: int,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> FrameDataset:
    """Run every job (in `workers` processes) and flatten the episodes into one FrameDataset."""
    arguments = [(job, encoder_size, chunk_size) for job in jobs]
    results: list[dict[str, Any]] = []
    if workers <= 1:
        _worker_init()
        for i, argument in enumerate(arguments):
            results.append(_run_job(argument))
            if progress:
                progress(i + 1, len(arguments))
    else:
        # spawn: MuJoCo's GL context and torch's thread pool do not survive fork
        context = multiprocessing.get_context("spawn")
        with context.Pool(workers, initializer=_worker_init) as pool:
            for result in pool.imap(_run_job, arguments, chunksize=2):
                results.append(result)
                if progress:
                    progress(len(results), len(arguments))
    return _flatten(results, list(tasks))


def _flatten(results: Iterable[dict[str, Any]], tasks: list[str]) -> FrameDataset:
    results = list(results)
    if not results:
        raise ValueError("no episodes were collected")
    instructions = [""] * len(tasks)
    for result in results:
        instructions[tasks.index(result["meta"]["task"])] = result["instruction"]
    n_max = max(r["objects"].shape[1] for r in results)
    lengths = [len(r["frames"]) for r in results]
    return FrameDataset(
        frames=np.concatenate([r["frames"] for r in results]),
        states=np.concatenate([r["states"] for r in results]),
        chunks=np.concatenate([r["chunks"] for r in results]),
        objects=np.concatenate([_pad_objects(r["objects"], n_max) for r in results]),
        object_mask=np.concatenate(
            [_pad_objects(np.ones(r["objects"].shape[:2], dtype=bool), n_max) for r in results]
        ),
        task_index=np.concatenate(
            [np.full(n, tasks.index(r["meta"]["task"])) for r, n in zip(results, lengths, strict=True)]
        ),
        episode_index=np.concatenate([np.full(n, i) for i, n in enumerate(lengths)]),
        tasks=tasks,
        instructions=instructions,
        episodes=[r["meta"] for r in results],
    )


def _pad_objects(array: np.ndarray, n_max: int) -> np.ndarray:
    missing = n_max - array.shape[1]
    if missing <= 0:
        return array
    pad = [(0, 0), (0, missing)] + [(0, 0)] * (array.ndim - 2)
    return np.pad(array, pad)
