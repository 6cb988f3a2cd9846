"""Rollouts for the CLI: per-task success counts over seeded episodes, optionally filmed."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from expres.clients.sim.domains import DomainSpec
from expres.clients.sim.render import RenderQuality
from expres.clients.sim.rollout import Policy, expert_policy, make_env, run_episode, write_video


def random_policy(seed: int) -> Policy:
    rng = np.random.default_rng(seed)

    def act(obs: dict[str, np.ndarray], info: dict[str, Any]) -> np.ndarray:
        from expres.clients.sim.env import ACTION_HIGH, ACTION_LOW

        return rng.uniform(ACTION_LOW, ACTION_HIGH).astype(np.float32)

    return act


def video_path(video: str, task: str, several: bool) -> Path:
    path = Path(video)
    return path.with_name(f"{path.stem}-{task}{path.suffix}") if several else path


def rollout_tasks(
    tasks: list[str],
    domain: DomainSpec,
    policy_name: str,
    episodes: int,
    seed: int,
    noise: float,
    image_size: int,
    render_quality: RenderQuality,
    video: str | None,
    progress: Callable[[str], Any] | None = None,
) -> dict[str, dict[str, Any]]:
    if video is not None and Path(video).suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"--video must end in .mp4 or .gif, got {video!r}")
    results: dict[str, dict[str, Any]] = {}
    for task in tasks:
        env = make_env(task=task, domain=domain, image_size=image_size, render_quality=render_quality)
        policy = expert_policy if policy_name == "expert" else random_policy(seed)
        frames: list[np.ndarray] = []
        successes, steps = 0, []
        try:
            for index in range(episodes):
                episode = run_episode(env, seed + index, policy, noise=noise, record=video is not None)
                successes += episode.success
                steps.append(episode.steps)
                frames.extend(episode.images)
        finally:
            env.close()
        row: dict[str, Any] = {
            "successes": successes,
            "episodes": episodes,
            "mean_steps": float(np.mean(steps)),
        }
        if video is not None:
            row["video"] = str(write_video(frames, video_path(video, task, len(tasks) > 1)))
        results[task] = row
        if progress is not None:
            where = f"  video: {row['video']}" if "video" in row else ""
            progress(f"{task:<22} {successes}/{episodes}  mean steps {row['mean_steps']:.1f}{where}")
    return results


def save_picture(
    task: str, domain: str, seed: int, steps: int, image_size: int, render_quality: RenderQuality, out: str
) -> Path:
    """The third-person image after `steps` expert steps, as a PNG (README pictures of the domains)."""
    from PIL import Image

    env = make_env(task=task, domain=domain, image_size=image_size, render_quality=render_quality)
    try:
        obs, info = env.reset(seed=seed)
        for _ in range(steps):
            obs, _, terminated, truncated, info = env.step(info["expert_action"])
            if terminated or truncated:
                break
    finally:
        env.close()
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(obs["image"]).save(path, optimize=True)
    return path
