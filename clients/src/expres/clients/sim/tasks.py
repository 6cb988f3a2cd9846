"""The five tasks of the paper's physical evaluation: objects, layouts, goals, success and experts.

Success follows the paper's success-detection rule: the task object is within 5 cm of its goal position,
the fingers' contact force on it is within 2 N of the force the task expects (0 N: every task ends with
the hand off the object), and the step count is below t_max.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from expres.clients.sim.experts import PickAndPlace, Push
from expres.clients.sim.world import WorldState

GOAL_TOLERANCE = 0.05  # m
FORCE_TOLERANCE = 2.0  # N


@dataclass(frozen=True)
class SpawnRegion:
    """Nominal x-y box (base frame) for one object's centre, and its yaw range in radians."""

    centre: tuple[float, float]
    half_extent: tuple[float, float]
    yaw: tuple[float, float] = (-np.pi, np.pi)


@dataclass(frozen=True)
class Task:
    name: str
    instruction: str
    roles: tuple[str, ...]  # objects in the scene; `object_positions` follows this order
    spawn: dict[str, SpawnRegion]
    goal_role: str  # the object whose distance to the goal decides success
    goal: Callable[[WorldState], np.ndarray]
    expert: Callable[[WorldState], np.ndarray]
    expected_force: float = 0.0
    min_separation: float = 0.04  # clearance between objects' outlines at spawn

    # The point of the goal object that must reach the goal; its centre unless the task says otherwise.
    goal_point: Callable[[WorldState], np.ndarray] | None = None

    def goal_distance(self, world: WorldState) -> float:
        point = self.goal_point(world) if self.goal_point else world.objects[self.goal_role].pos
        return float(np.linalg.norm(point - self.goal(world)))

    def is_success(self, world: WorldState, t_max: int) -> bool:
        close = self.goal_distance(world) < GOAL_TOLERANCE
        force_ok = abs(world.grip_force(self.goal_role) - self.expected_force) < FORCE_TOLERANCE
        return close and force_ok and world.step < t_max


def _resting_inside(world: WorldState, inner: str, outer: str) -> np.ndarray:
    """Centre of `inner` when it rests on the floor of the bowl `outer`."""
    bowl = world.objects[outer]
    floor_top = bowl.pos[2] - bowl.model.half_height + 0.008
    return np.array([bowl.pos[0], bowl.pos[1], floor_top + world.objects[inner].model.half_height])


def _beside(world: WorldState, mover: str, anchor: str, gap: float) -> np.ndarray:
    """Where `mover` stands upright next to `anchor`, on the side it comes from, `gap` m apart."""
    anchor_pose, mover_pose = world.objects[anchor], world.objects[mover]
    direction = mover_pose.pos[:2] - anchor_pose.pos[:2]
    norm = float(np.linalg.norm(direction))
    unit = direction / norm if norm > 1e-6 else np.array([0.0, -1.0])
    standoff = anchor_pose.model.radius + mover_pose.model.radius + gap
    return np.array([*(anchor_pose.pos[:2] + unit * standoff), mover_pose.model.half_height])


def _body_grasp(role: str, above_centre: float) -> Callable[[WorldState], np.ndarray]:
    def grasp(world: WorldState) -> np.ndarray:
        pose = world.objects[role]
        return np.array([pose.pos[0], pose.pos[1], pose.pos[2] + above_centre * pose.model.half_height])

    return grasp


def _rim_grasp(role: str) -> Callable[[WorldState], np.ndarray]:
    """Pinch the bowl wall on its +y side, one finger inside, one outside (the fingers close along y)."""

    def grasp(world: WorldState) -> np.ndarray:
        pose = world.objects[role]
        rim_top = pose.pos[2] + pose.model.half_height
        wall_radius = pose.model.radius - 0.01  # the wall slopes inwards below the rim
        return np.array([pose.pos[0], pose.pos[1] + wall_radius, rim_top + 0.022])

    return grasp


def _near(
    goal: Callable[[WorldState], np.ndarray], role: str, tolerance: float
) -> Callable[[WorldState], bool]:
    def placed(world: WorldState) -> bool:
        return float(np.linalg.norm(world.objects[role].pos - goal(world))) < tolerance

    return placed


# --- place_mug_in_bowl -------------------------------------------------------------------------------
def _mug_goal(world: WorldState) -> np.ndarray:
    return _resting_inside(world, "mug", "bowl")


PLACE_MUG = Task(
    name="place_mug_in_bowl",
    instruction="place the white mug in the bowl",
    roles=("mug", "bowl"),
    spawn={
        # The handle points away from the robot (+x) within +-35 deg, clear of the fingers closing along y.
        "mug": SpawnRegion((0.53, -0.13), (0.05, 0.05), (-0.6, 0.6)),
        "bowl": SpawnRegion((0.62, 0.13), (0.05, 0.05)),
    },
    goal_role="mug",
    goal=_mug_goal,
    expert=PickAndPlace("mug", _body_grasp("mug", 0.35), _mug_goal, _near(_mug_goal, "mug", 0.03)),
)


# --- stack_bowls --------------------------------------------------------------------------------------
def _stack_goal(world: WorldState) -> np.ndarray:
    return _resting_inside(world, "small_bowl", "large_bowl")


STACK_BOWLS = Task(
    name="stack_bowls",
    instruction="stack all the bowls",
    roles=("small_bowl", "large_bowl"),
    spawn={
        "small_bowl": SpawnRegion((0.52, -0.14), (0.05, 0.04)),
        "large_bowl": SpawnRegion((0.58, 0.12), (0.05, 0.05)),
    },
    goal_role="small_bowl",
    goal=_stack_goal,
    expert=PickAndPlace(
        "small_bowl", _rim_grasp("small_bowl"), _stack_goal, _near(_stack_goal, "small_bowl", 0.03), 0.012
    ),
)


# --- push_bowl_to_glass -------------------------------------------------------------------------------
PUSH_GAP = 0.02  # the bowl ends 2 cm from the glass: "near", without knocking it


def _bowl_goal(world: WorldState) -> np.ndarray:
    goal = _beside(world, "gray_bowl", "gray_glass", PUSH_GAP)
    goal[2] = world.objects["gray_bowl"].model.half_height
    return goal


def _towards_glass(world: WorldState) -> np.ndarray:
    delta = world.objects["gray_glass"].pos[:2] - world.objects["gray_bowl"].pos[:2]
    return delta / max(float(np.linalg.norm(delta)), 1e-6)


def _bowl_remaining(world: WorldState) -> float:
    return float((_bowl_goal(world)[:2] - world.objects["gray_bowl"].pos[:2]) @ _towards_glass(world))


def _bowl_push_height(world: WorldState) -> float:
    # Fingertips (4.5 cm below the TCP) low on the sloping wall: pushed higher up, the slope turns the
    # push into a downward wedge and the bowl sticks to the table.
    bowl_height = 2 * world.objects["gray_bowl"].model.half_height
    return max(0.3 * bowl_height, 0.008) + 0.045


PUSH_BOWL = Task(
    name="push_bowl_to_glass",
    instruction="push the gray bowl near the gray glass",
    roles=("gray_bowl", "gray_glass"),
    spawn={
        "gray_bowl": SpawnRegion((0.5, -0.13), (0.05, 0.04)),
        "gray_glass": SpawnRegion((0.62, 0.13), (0.05, 0.05)),
    },
    goal_role="gray_bowl",
    goal=_bowl_goal,
    expert=Push(
        "gray_bowl",
        direction=_towards_glass,
        remaining=_bowl_remaining,
        contact_z=_bowl_push_height,
        contact_radius=lambda world: world.objects["gray_bowl"].model.radius + 0.012,
        done=lambda world: _bowl_remaining(world) < 0.012,
    ),
    min_separation=0.12,  # room for the push: the bowl starts well away from its goal
)


# --- knock_over_can -----------------------------------------------------------------------------------
KNOCK_DIRECTION = np.array([1.0, 0.0])  # away from the robot


def _can_top(world: WorldState) -> np.ndarray:
    can = world.objects["pringles_can"]
    return can.pos + can.up_axis * can.model.half_height


def _fallen_goal(world: WorldState) -> np.ndarray:
    """Where the centre of the can's lid is once the can lies on its side: one radius above the table.

    The lid, not the centre, is tracked: a short can's centre is within 5 cm of its lying height even
    while it stands, its lid never is (it drops by the full height minus the radius)."""
    top = _can_top(world)
    return np.array([top[0], top[1], world.objects["pringles_can"].model.radius])


def _push_height(world: WorldState) -> float:
    # Fingertips (4.5 cm below the TCP) strike at three quarters of the can's height.
    return 1.5 * world.objects["pringles_can"].model.half_height + 0.045


KNOCK_CAN = Task(
    name="knock_over_can",
    instruction="knock over the pringles can",
    roles=("pringles_can",),
    spawn={"pringles_can": SpawnRegion((0.6, 0.0), (0.05, 0.1))},
    goal_role="pringles_can",
    goal=_fallen_goal,
    goal_point=_can_top,
    expert=Push(
        "pringles_can",
        direction=lambda world: KNOCK_DIRECTION,
        remaining=lambda world: 0.08,
        contact_z=_push_height,
        contact_radius=lambda world: world.objects["pringles_can"].model.radius + 0.012,
        done=lambda world: world.objects["pringles_can"].tilt > 0.5,
        speed=0.035,
    ),
)


# --- move_can_next_to_can -----------------------------------------------------------------------------
CAN_GAP = 0.04  # wide enough for the finger that sits between the cans when the 7up is set down


def _can_goal(world: WorldState) -> np.ndarray:
    return _beside(world, "sevenup_can", "pepsi_can", CAN_GAP)


MOVE_CAN = Task(
    name="move_can_next_to_can",
    instruction="move the 7up can next to the pepsi can",
    roles=("sevenup_can", "pepsi_can"),
    spawn={
        "sevenup_can": SpawnRegion((0.52, -0.14), (0.05, 0.05)),
        "pepsi_can": SpawnRegion((0.6, 0.12), (0.05, 0.05)),
    },
    goal_role="sevenup_can",
    goal=_can_goal,
    expert=PickAndPlace(
        "sevenup_can", _body_grasp("sevenup_can", 0.4), _can_goal, _near(_can_goal, "sevenup_can", 0.03)
    ),
    min_separation=0.12,
)

TASKS: dict[str, Task] = {
    task.name: task for task in (PLACE_MUG, STACK_BOWLS, PUSH_BOWL, KNOCK_CAN, MOVE_CAN)
}


class TaskError(ValueError):
    pass


def task_names() -> list[str]:
    return list(TASKS)


def get_task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise TaskError(f"unknown task {name!r}; expected one of {task_names()}") from None
