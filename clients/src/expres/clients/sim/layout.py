"""Random initial layouts: each object somewhere in its task's spawn region, none overlapping."""

from __future__ import annotations

import math

import numpy as np

from expres.clients.sim.domains import DomainSpec
from expres.clients.sim.scene import TABLE_TOP_Z, Scene
from expres.clients.sim.tasks import SpawnRegion, Task

MAX_TRIES = 200
# Distractors go where no task needs the hand: the far corners of the workspace.
DISTRACTOR_REGIONS = (
    SpawnRegion((0.72, -0.26), (0.05, 0.05)),
    SpawnRegion((0.72, 0.26), (0.05, 0.05)),
    SpawnRegion((0.32, 0.3), (0.03, 0.04)),
    SpawnRegion((0.32, -0.3), (0.03, 0.04)),
)
SPAWN_LIFT = 0.002  # start just above the table; the reset lets objects settle


class LayoutError(RuntimeError):
    pass


def shifted(region: SpawnRegion, domain: DomainSpec) -> SpawnRegion:
    spawn = domain.spawn
    centre = (region.centre[0] + spawn.offset[0], region.centre[1] + spawn.offset[1])
    half = (region.half_extent[0] * spawn.scale, region.half_extent[1] * spawn.scale)
    return SpawnRegion(centre, half, region.yaw)


def sample_layout(
    task: Task, scene: Scene, domain: DomainSpec, rng: np.random.Generator
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Body name -> (position, quaternion) for every free object of the scene."""
    placed: list[tuple[np.ndarray, float]] = []
    layout: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for role in task.roles:
        obj = scene.objects[role]
        region = shifted(task.spawn[role], domain)
        xy = _sample_clear(region, obj.radius, placed, task.min_separation, rng, role)
        yaw = rng.uniform(*region.yaw)
        placed.append((xy, obj.radius))
        layout[obj.body] = (
            np.array([xy[0], xy[1], TABLE_TOP_Z + obj.half_height + SPAWN_LIFT]),
            _yaw_quat(yaw),
        )
    for index, obj in enumerate(scene.distractors):
        region = DISTRACTOR_REGIONS[index % len(DISTRACTOR_REGIONS)]
        xy = _sample_clear(region, obj.radius, placed, 0.02, rng, obj.body)
        placed.append((xy, obj.radius))
        layout[obj.body] = (
            np.array([xy[0], xy[1], TABLE_TOP_Z + obj.half_height + SPAWN_LIFT]),
            _yaw_quat(rng.uniform(-math.pi, math.pi)),
        )
    return layout


def _sample_clear(
    region: SpawnRegion,
    radius: float,
    placed: list[tuple[np.ndarray, float]],
    separation: float,
    rng: np.random.Generator,
    what: str,
) -> np.ndarray:
    low = np.asarray(region.centre) - np.asarray(region.half_extent)
    high = np.asarray(region.centre) + np.asarray(region.half_extent)
    for _ in range(MAX_TRIES):
        xy = rng.uniform(low, high)
        if all(
            np.linalg.norm(xy - other) >= radius + other_radius + separation for other, other_radius in placed
        ):
            return xy
    raise LayoutError(f"could not place {what} clear of the other objects; its spawn region is too crowded")


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
