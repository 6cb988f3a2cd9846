"""Scripted experts: closed-loop functions of the world state that produce the clean action a*.

Each strategy reads only the current `WorldState` (object poses, TCP pose, gripper width, finger contact
forces), never an internal phase counter, so it stays a valid label when another policy drives and can be
queried at any step (DAgger-style relabelling). Motions are straight lines at a bounded speed that slow
down only in the last step before a target; the gripper acts in the same step that the arm arrives.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from expres.clients.sim.control import matrix_rpy
from expres.clients.sim.world import WorldState

OPEN, CLOSE = -1.0, 1.0
SPEED = 0.04  # m per control step at cruise (0.4 m/s at 10 Hz)
PUSH_SPEED = 0.025
TURN_SPEED = 0.15  # rad per control step
SAFE_Z = 0.22  # TCP height at which the fingers clear every object
GRASP_TOLERANCE = 0.008


def move(ee: np.ndarray, target: Sequence[float] | np.ndarray, speed: float = SPEED) -> np.ndarray:
    """Straight-line step towards the target, at most `speed` long."""
    delta = np.asarray(target, dtype=float) - ee
    length = float(np.linalg.norm(delta))
    return delta if length <= speed else delta * (speed / length)


def level_gripper(ee_mat: np.ndarray) -> np.ndarray:
    """Rotation step back to the nominal pointing-down orientation (the TCP frame's identity)."""
    return np.clip(-matrix_rpy(ee_mat), -TURN_SPEED, TURN_SPEED)


def action(world: WorldState, delta_pos: np.ndarray, grip: float) -> np.ndarray:
    return np.concatenate([delta_pos, level_gripper(world.ee_mat), [grip]]).astype(np.float32)


def funnel_height(floor_z: float, xy_error: float, ceiling: float = SAFE_Z) -> float:
    """Approach height: high while far in x-y, descending as the gripper lines up over its target."""
    return min(ceiling, floor_z + 2.5 * max(xy_error - GRASP_TOLERANCE, 0.0))


@dataclass(frozen=True)
class PickAndPlace:
    """Grasp one object, carry it, set it down where `place_target` says its centre should rest."""

    role: str
    grasp_point: Callable[[WorldState], np.ndarray]  # TCP position that grasps the object
    place_target: Callable[[WorldState], np.ndarray]  # object centre at release
    placed: Callable[[WorldState], bool]  # the object is where it should be (then retreat)
    release_clearance: float = 0.008

    def __call__(self, world: WorldState) -> np.ndarray:
        ee = world.ee_pos
        if world.is_held(self.role):
            return self._carry(world)
        if self.placed(world):
            # Done: rise straight up with the gripper open, clear of the object.
            return action(world, move(ee, [ee[0], ee[1], SAFE_Z]), OPEN)
        return self._grasp(world)

    def _grasp(self, world: WorldState) -> np.ndarray:
        ee, target = world.ee_pos, self.grasp_point(world)
        xy_error = float(np.linalg.norm(target[:2] - ee[:2]))
        at_grasp = xy_error < GRASP_TOLERANCE and abs(ee[2] - target[2]) < GRASP_TOLERANCE
        if at_grasp:
            return action(world, np.zeros(3), CLOSE)
        object_width = 2 * world.objects[self.role].model.radius
        opened = world.gripper_width > min(object_width + 0.01, 0.075) or xy_error > 0.05
        if not opened and ee[2] < target[2] + 0.05:
            # A closed or half-open hand next to the object: open it and back off upwards before going in.
            return action(world, move(ee, [ee[0], ee[1], target[2] + 0.06]), OPEN)
        goal = np.array([target[0], target[1], funnel_height(target[2], xy_error)])
        return action(world, move(ee, goal), OPEN)

    def _carry(self, world: WorldState) -> np.ndarray:
        ee, obj = world.ee_pos, world.objects[self.role]
        rest = self.place_target(world)
        # Where the TCP must go so that the object, as it hangs in the hand now, lands on `rest`.
        tcp_goal = ee + (rest - obj.pos)
        tcp_goal[2] += self.release_clearance
        xy_error = float(np.linalg.norm(tcp_goal[:2] - ee[:2]))
        carry_z = max(tcp_goal[2] + 0.06, SAFE_Z - 0.04)
        if xy_error > 0.01:
            # Lift before travelling, then glide level: the xy speed grows as the hand rises.
            lift_fraction = np.clip((ee[2] - tcp_goal[2]) / 0.06, 0.2, 1.0)
            # Far from the drop point the hand never sinks; near it, it settles to the carry height.
            travel_z = max(carry_z, ee[2]) if xy_error > 0.05 else carry_z
            step = move(ee, [tcp_goal[0], tcp_goal[1], travel_z])
            step[:2] *= lift_fraction
            return action(world, step, CLOSE)
        if ee[2] - tcp_goal[2] < 0.006:
            return action(world, np.zeros(3), OPEN)
        return action(world, move(ee, tcp_goal), CLOSE)


@dataclass(frozen=True)
class Push:
    """Push an object along a line with the closed gripper, then back away."""

    role: str
    direction: Callable[[WorldState], np.ndarray]  # unit x-y push direction
    remaining: Callable[[WorldState], float]  # metres still to push along `direction`
    contact_z: Callable[[WorldState], float]  # TCP height while pushing
    contact_radius: Callable[[WorldState], float]  # object centre to TCP distance at contact
    done: Callable[[WorldState], bool]
    speed: float = PUSH_SPEED

    def __call__(self, world: WorldState) -> np.ndarray:
        ee = world.ee_pos
        obj = world.objects[self.role]
        u = self.direction(world)
        if self.done(world):
            back = ee.copy()
            back[:2] -= 0.05 * u
            back[2] = max(ee[2], self.contact_z(world)) + 0.05
            return action(world, move(ee, back), CLOSE)
        z = self.contact_z(world)
        radius = self.contact_radius(world)
        relative = ee[:2] - obj.pos[:2]
        along = float(relative @ u)
        lateral = float(np.linalg.norm(relative - along * u))
        behind = obj.pos[:2] - u * (radius + 0.02)
        in_line = lateral < 0.02 and along < -radius + 0.015 and abs(ee[2] - z) < 0.015
        if in_line:
            remaining = self.remaining(world)
            target = np.array([*(ee[:2] + u * min(remaining + 0.005, 0.1)), z])
            target[:2] -= (relative - along * u) * 1.0  # steer back onto the line through the centre
            return action(world, move(ee, target, self.speed), CLOSE)
        xy_error = float(np.linalg.norm(behind - ee[:2]))
        # Stay high while not behind the object so the hand never sweeps across it.
        height = z if xy_error < 0.015 else max(funnel_height(z, xy_error), self.clearance_z(world))
        return action(world, move(ee, [behind[0], behind[1], height]), CLOSE)

    def clearance_z(self, world: WorldState) -> float:
        obj = world.objects[self.role]
        return float(obj.pos[2] + obj.model.half_height + 0.06)
