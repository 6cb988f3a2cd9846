"""A read-only snapshot of what the tasks, the success detector and the experts look at."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from expres.clients.sim import robot
from expres.clients.sim.control import ArmKinematics
from expres.clients.sim.objects import ObjectModel

HOLD_FORCE = 0.5  # N on each finger: below this the fingers are only brushing the object


@dataclass(frozen=True)
class ObjectPose:
    model: ObjectModel
    pos: np.ndarray  # geometric centre, base frame
    mat: np.ndarray  # 3x3 rotation

    @property
    def up_axis(self) -> np.ndarray:
        return self.mat[:, 2]

    @property
    def tilt(self) -> float:
        """Angle between the object's axis and the vertical, radians."""
        return float(np.arccos(np.clip(self.up_axis[2], -1.0, 1.0)))


@dataclass(frozen=True)
class WorldState:
    step: int
    ee_pos: np.ndarray
    ee_mat: np.ndarray
    gripper_width: float  # metres between the fingers' travel stops, 0 closed .. 0.08 open
    objects: dict[str, ObjectPose]
    finger_forces: dict[str, tuple[float, float]]  # role -> normal force on (left, right) finger, N

    def grip_force(self, role: str) -> float:
        """Total normal force the fingers exert on one object: the success detector's gripper force."""
        left, right = self.finger_forces.get(role, (0.0, 0.0))
        return left + right

    def is_held(self, role: str) -> bool:
        left, right = self.finger_forces.get(role, (0.0, 0.0))
        return left > HOLD_FORCE and right > HOLD_FORCE


class WorldReader:
    """Builds `WorldState`s from one model; caches the ids it needs."""

    def __init__(
        self, model: mujoco.MjModel, kinematics: ArmKinematics, objects: dict[str, ObjectModel]
    ) -> None:
        self.model = model
        self.kinematics = kinematics
        self.objects = objects
        self.body_ids = {role: model.body(obj.body).id for role, obj in objects.items()}
        self.role_of_body = {body: role for role, body in self.body_ids.items()}
        self.finger_bodies = tuple(model.body(robot.PREFIX + name).id for name in robot.FINGER_BODIES)
        self.base_body = model.body(robot.PREFIX + "panda0_link0").id
        self._force = np.zeros(6)

    def read(self, data: mujoco.MjData, step: int) -> WorldState:
        base_pos, base_mat = self.base_pose(data)
        ee_pos, ee_mat = self.kinematics.tcp_pose(data)
        poses = {
            role: ObjectPose(
                self.objects[role],
                base_mat.T @ (data.xpos[body] - base_pos),
                base_mat.T @ data.xmat[body].reshape(3, 3),
            )
            for role, body in self.body_ids.items()
        }
        width = float(data.qpos[self.kinematics.finger_qpos].sum())
        return WorldState(
            step,
            base_mat.T @ (ee_pos - base_pos),
            base_mat.T @ ee_mat,
            width,
            poses,
            self.finger_forces(data),
        )

    def base_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        return data.xpos[self.base_body].copy(), data.xmat[self.base_body].reshape(3, 3).copy()

    def finger_forces(self, data: mujoco.MjData) -> dict[str, tuple[float, float]]:
        forces = {role: [0.0, 0.0] for role in self.objects}
        geom_body = self.model.geom_bodyid
        for i in range(data.ncon):
            contact = data.contact[i]
            bodies = (geom_body[contact.geom1], geom_body[contact.geom2])
            for finger_index, finger in enumerate(self.finger_bodies):
                if finger not in bodies:
                    continue
                other = bodies[1] if bodies[0] == finger else bodies[0]
                role = self.role_of_body.get(int(other))
                if role is None:
                    continue
                mujoco.mj_contactForce(self.model, data, i, self._force)
                forces[role][finger_index] += abs(float(self._force[0]))
        return {role: (pair[0], pair[1]) for role, pair in forces.items()}
