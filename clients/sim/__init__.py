"""MuJoCo Franka Panda tabletop simulator: five tasks, scripted experts, success detection, domains.

Public API (imported lazily, so `import clients.sim` stays cheap for the CLI):

    make_env(task, domain, image_size=224, seed=None, wrist_camera=False, render_quality="fast")
    task_names(), domain_names(), load_domain(name | path | DomainSpec)
    run_expert_episode(task, domain, seed, image_size=224, noise=0.0)
    STATE_LAYOUT, STATE_DIM, ACTION_LOW, ACTION_HIGH, ENV_ID, DomainSpec, FrankaTabletopEnv
"""

from __future__ import annotations

import importlib
import os
from typing import Any

# MuJoCo picks its GL backend when `mujoco` is first imported, so the headless default (EGL when no
# display is configured) must be in place before any submodule of this package imports it.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"
if os.environ.get("MUJOCO_GL") in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

_EXPORTS = {
    "make_env": "clients.sim.rollout",
    "run_expert_episode": "clients.sim.rollout",
    "run_episode": "clients.sim.rollout",
    "write_video": "clients.sim.rollout",
    "task_names": "clients.sim.tasks",
    "get_task": "clients.sim.tasks",
    "TaskError": "clients.sim.tasks",
    "domain_names": "clients.sim.domains",
    "load_domain": "clients.sim.domains",
    "DomainSpec": "clients.sim.domains",
    "CameraRandomization": "clients.sim.domains",
    "DomainError": "clients.sim.domains",
    "FrankaTabletopEnv": "clients.sim.env",
    "STATE_LAYOUT": "clients.sim.env",
    "STATE_DIM": "clients.sim.env",
    "ACTION_LOW": "clients.sim.env",
    "ACTION_HIGH": "clients.sim.env",
    "ENV_ID": "clients.sim.env",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'clients.sim' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
