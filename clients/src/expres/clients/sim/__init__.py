"""MuJoCo Franka Panda tabletop simulator: five tasks, scripted experts, success detection, domains.

Public API (imported lazily, so `import expres.clients.sim` stays cheap for the CLI):

    make_env(task, domain, image_size=224, seed=None, wrist_camera=False, render_quality="fast")
    task_names(), domain_names(), load_domain(name | path | DomainSpec)
    run_expert_episode(task, domain, seed, image_size=224, noise=0.0)
    expert_takeover(env)   (the expert drives an episode on from where another driver left it)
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
    "make_env": "expres.clients.sim.rollout",
    "run_expert_episode": "expres.clients.sim.rollout",
    "run_episode": "expres.clients.sim.rollout",
    "expert_takeover": "expres.clients.sim.rollout",
    "write_video": "expres.clients.sim.rollout",
    "task_names": "expres.clients.sim.tasks",
    "get_task": "expres.clients.sim.tasks",
    "TaskError": "expres.clients.sim.tasks",
    "domain_names": "expres.clients.sim.domains",
    "load_domain": "expres.clients.sim.domains",
    "DomainSpec": "expres.clients.sim.domains",
    "CameraRandomization": "expres.clients.sim.domains",
    "DomainError": "expres.clients.sim.domains",
    "FrankaTabletopEnv": "expres.clients.sim.env",
    "STATE_LAYOUT": "expres.clients.sim.env",
    "STATE_DIM": "expres.clients.sim.env",
    "ACTION_LOW": "expres.clients.sim.env",
    "ACTION_HIGH": "expres.clients.sim.env",
    "ENV_ID": "expres.clients.sim.env",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'expres.clients.sim' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
