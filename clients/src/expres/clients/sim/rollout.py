"""Episodes driven by the scripted expert (or any policy callable), and videos of them."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from expres.clients.sim.domains import DomainSpec
from expres.clients.sim.env import ACTION_HIGH, FrankaTabletopEnv
from expres.clients.sim.render import RenderQuality

Policy = Callable[[dict[str, np.ndarray], dict[str, Any]], np.ndarray]
NOISE_SEED_OFFSET = 1_000_003  # the executed-motion noise stream is independent of the layout stream


def make_env(
    task: str = "place_mug_in_bowl",
    domain: str | Path | DomainSpec = "source",
    image_size: int = 224,
    seed: int | None = None,
    wrist_camera: bool = False,
    render_quality: RenderQuality = "fast",
    **kwargs: Any,
) -> FrankaTabletopEnv:
    """The tabletop environment; `domain` is a preset name, a JSON/YAML file or a `DomainSpec`."""
    return FrankaTabletopEnv(
        task=task,
        domain=domain,
        image_size=image_size,
        seed=seed,
        wrist_camera=wrist_camera,
        render_quality=render_quality,
        **kwargs,
    )


def expert_policy(obs: dict[str, np.ndarray], info: dict[str, Any]) -> np.ndarray:
    return np.asarray(info["expert_action"], dtype=np.float32)


@dataclass
class Episode:
    images: list[np.ndarray] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)  # clean expert labels a*
    executed: list[np.ndarray] = field(default_factory=list)  # what was actually sent to the robot
    object_positions: list[np.ndarray] = field(default_factory=list)
    success: bool = False
    steps: int = 0


def run_episode(
    env: FrankaTabletopEnv, seed: int, policy: Policy = expert_policy, noise: float = 0.0, record: bool = True
) -> Episode:
    """One episode from `reset(seed)` until success or t_max; every step is recorded with its expert label.

    `noise` is the standard deviation, as a fraction of each action bound, of Gaussian noise added to
    the executed arm motion (never the gripper, never the recorded label).
    """
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    rng = np.random.default_rng(seed + NOISE_SEED_OFFSET)
    obs, info = env.reset(seed=seed)
    return continue_episode(env, obs, info, policy, noise, record, rng)


def continue_episode(
    env: FrankaTabletopEnv,
    obs: dict[str, np.ndarray],
    info: dict[str, Any],
    policy: Policy = expert_policy,
    noise: float = 0.0,
    record: bool = True,
    rng: np.random.Generator | None = None,
) -> Episode:
    """Drives the episode on from `obs` (the env's state now: `env.observe()` after another driver
    stopped) until success or t_max, recording from here."""
    if noise > 0 and rng is None:
        raise ValueError("noise needs an rng")
    episode = Episode()
    while True:
        command = np.asarray(policy(obs, info), dtype=np.float32)
        if record:
            episode.images.append(obs["image"])
            episode.states.append(obs["state"])
            episode.actions.append(info["expert_action"])
            episode.object_positions.append(info["object_positions"])
        if noise > 0 and rng is not None:
            command = command.copy()
            command[:6] += rng.normal(0.0, noise, size=6).astype(np.float32) * ACTION_HIGH[:6]
        episode.executed.append(command)
        obs, _, terminated, truncated, info = env.step(command)
        episode.steps += 1
        if terminated or truncated:
            episode.success = bool(info["success"])
            if record:
                episode.images.append(obs["image"])
            return episode


def episode_arrays(env: FrankaTabletopEnv, episode: Episode) -> dict[str, Any]:
    """A recorded episode as arrays: images (T,H,W,3) uint8, states (T,D), actions (T,7) clean expert
    labels, object_positions (T,n,3), plus instruction, task, domain, success and the final image."""
    return {
        "images": np.stack(episode.images[:-1]),
        "states": np.stack(episode.states).astype(np.float32),
        "actions": np.stack(episode.actions).astype(np.float32),
        "object_positions": np.stack(episode.object_positions).astype(np.float32),
        "instruction": env.task.instruction,
        "task": env.task.name,
        "domain": env.domain.name,
        "success": episode.success,
        "final_image": episode.images[-1],
    }


def expert_takeover(env: FrankaTabletopEnv) -> dict[str, Any]:
    """The scripted expert takes the episode over where the env stands (an operator's intervention)
    and drives it to success or t_max: the corrective demonstration from that state, as arrays."""
    obs, info = env.observe()
    return episode_arrays(env, continue_episode(env, obs, info))


def run_expert_episode(
    task: str,
    domain: str | Path | DomainSpec,
    seed: int,
    image_size: int = 224,
    noise: float = 0.0,
    env: FrankaTabletopEnv | None = None,
) -> dict[str, Any]:
    """An expert demonstration as arrays: images (T,H,W,3) uint8, states (T,D), actions (T,7) clean
    expert labels, object_positions (T,n,3), plus instruction and success. Pass `env` to reuse one."""
    owned = env is None
    env = env or make_env(task=task, domain=domain, image_size=image_size)
    try:
        episode = run_episode(env, seed, noise=noise)
    finally:
        if owned:
            env.close()
    return episode_arrays(env, episode)


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: int = 10) -> Path:
    """mp4 (imageio-ffmpeg) or gif, chosen by the file extension."""
    import imageio.v2 as imageio

    target = Path(path)
    suffix = target.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise ValueError(f"video path must end in .mp4 or .gif, got {target.name!r}")
    target.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        imageio.mimsave(target, list(frames), duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(target, list(frames), fps=fps, macro_block_size=1)
    return target
