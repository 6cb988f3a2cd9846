"""`expres bench sim`: control steps per second with and without a camera, ms per frame at each render
quality, and the experts' success over many seeds, reported side by side from one run."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from expres.clients.sim.render import CameraRenderer
from expres.clients.sim.rollout import make_env, run_episode
from expres.clients.sim.scene import FRONT_CAMERA
from expres.clients.sim.tasks import task_names

BENCH_TASK = "place_mug_in_bowl"
FRAME_SIZE = 224
TARGETS = {"physics_steps_per_s": 400.0, "rendered_steps_per_s": 100.0}


def _steps_per_second(steps: int, render: bool) -> float:
    """Expert-driven control steps (IK, physics, state, expert label), with or without the camera image."""
    env = make_env(task=BENCH_TASK, domain="source", image_size=FRAME_SIZE)
    try:
        done, seed, elapsed = 0, 0, 0.0
        while done < steps:
            _, info = env.reset(seed=seed)
            seed += 1
            start = time.perf_counter()
            for _ in range(env.t_max):
                if render:
                    _, _, terminated, truncated, info = env.step(info["expert_action"])
                else:
                    env.advance(env.expert_action())
                    terminated = env.task.is_success(env.world, env.t_max)
                    truncated = env.world.step >= env.t_max
                done += 1
                if terminated or truncated or done >= steps:
                    break
            elapsed += time.perf_counter() - start
        return done / elapsed
    finally:
        env.close()


def _tracking() -> dict[str, float]:
    """Fraction of a 4 cm end-effector command the TCP covers within its control step, per direction."""
    env = make_env(task="knock_over_can", domain="source", image_size=16)
    try:
        fractions = {}
        for name, direction in (
            ("x", (1, 0, 0)),
            ("y", (0, 1, 0)),
            ("z", (0, 0, -1)),
            ("xy", (0.7071, 0.7071, 0)),
        ):
            env.reset(seed=0)
            command = np.zeros(7, dtype=np.float32)
            command[:3] = 0.04 * np.asarray(direction)
            command[6] = -1.0
            covered = []
            for _ in range(3):
                start = env.world.ee_pos.copy()
                env.advance(command)
                covered.append(
                    float((env.world.ee_pos - start) @ command[:3]) / float(command[:3] @ command[:3])
                )
            fractions[name] = float(np.mean(covered))
        return fractions
    finally:
        env.close()


def _ms_per_frame(quality: str, frames: int, domain: str = "source") -> float:
    env = make_env(task=BENCH_TASK, domain=domain, image_size=FRAME_SIZE, render_quality=quality)  # type: ignore[arg-type]
    try:
        env.reset(seed=0)
        renderer = CameraRenderer(env.model, FRAME_SIZE, FRAME_SIZE, quality)  # type: ignore[arg-type]
        renderer.render(env.data, FRONT_CAMERA)  # first frame uploads meshes and textures
        start = time.perf_counter()
        for _ in range(frames):
            renderer.render(env.data, FRONT_CAMERA)
        elapsed = time.perf_counter() - start
        renderer.close()
        return 1000.0 * elapsed / frames
    finally:
        env.close()


def _expert_success(
    seeds: int, progress: Callable[[str], Any] | None
) -> dict[str, dict[str, dict[str, int]]]:
    table: dict[str, dict[str, dict[str, int]]] = {}
    for domain in ("source", "target"):
        table[domain] = {}
        for task in task_names():
            env = make_env(task=task, domain=domain, image_size=64)
            try:
                wins = sum(run_episode(env, seed, record=False).success for seed in range(seeds))
            finally:
                env.close()
            table[domain][task] = {"successes": int(wins), "episodes": seeds}
            if progress is not None:
                progress(f"  expert {domain:<7} {task:<22} {wins}/{seeds}")
    return table


def run_benchmark(
    steps: int, expert_seeds: int, progress: Callable[[str], Any] | None = None
) -> dict[str, Any]:
    frames = max(50, steps // 3)
    report: dict[str, Any] = {
        "task": BENCH_TASK,
        "image_size": FRAME_SIZE,
        "physics_steps_per_s": _steps_per_second(steps, render=False),
        "rendered_steps_per_s": _steps_per_second(steps, render=True),
        "ms_per_frame": {
            "fast": _ms_per_frame("fast", frames),
            "full": _ms_per_frame("full", max(10, frames // 5)),
            "fast_reflective": _ms_per_frame("fast", frames, domain="ood_reflective"),
        },
        "targets": TARGETS,
        "tracking_fraction": _tracking(),
    }
    if progress is not None:
        ms = report["ms_per_frame"]
        progress(f"control steps/s (expert-driven, 10 Hz, {BENCH_TASK}):")
        progress(
            f"  physics only          {report['physics_steps_per_s']:8.1f}   target >= {TARGETS['physics_steps_per_s']:.0f}"
        )
        progress(
            f"  with one {FRAME_SIZE}px camera {report['rendered_steps_per_s']:8.1f}   target >= {TARGETS['rendered_steps_per_s']:.0f}"
        )
        progress(
            f"ms per {FRAME_SIZE}x{FRAME_SIZE} frame:  fast {ms['fast']:.2f}   full {ms['full']:.2f}   "
            f"(full/fast = {ms['full'] / ms['fast']:.1f}x; fast with reflections {ms['fast_reflective']:.2f})"
        )
        tracking = "  ".join(f"{k} {v:.2f}" for k, v in report["tracking_fraction"].items())
        progress(f"fraction of a 4 cm command covered in its step: {tracking}")
    if expert_seeds > 0:
        if progress is not None:
            progress(f"expert success over {expert_seeds} seeds:")
        report["expert_success"] = _expert_success(expert_seeds, progress)
    report["rendered_vs_physics"] = float(
        np.round(report["rendered_steps_per_s"] / report["physics_steps_per_s"], 3)
    )
    return report
