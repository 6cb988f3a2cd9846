"""End-effector delta control: damped least-squares differential IK onto the Panda's joint servos.

Each control step turns `[dx, dy, dz, droll, dpitch, dyaw]` (base frame, applied to the measured TCP
pose) into a joint target by a few damped least-squares iterations on a scratch copy of the kinematics,
with a null-space pull towards the ready posture so that the redundant elbow does not drift. The joint
position servos then track that target during the physics substeps.
"""

from __future__ import annotations

import mujoco
import numpy as np

from expres.clients.sim import robot

DAMPING = 0.05  # lambda of the DLS solve: keeps joint steps bounded near singularities
NULLSPACE_GAIN = 0.2
IK_ITERATIONS = 3
MAX_JOINT_STEP = 0.35  # rad per iteration; a bound on what one IK iteration may ask of a joint


class ArmKinematics:
    """Joint/actuator bookkeeping and the IK solver for one compiled model."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.scratch = mujoco.MjData(model)
        self.arm_qpos = np.array([model.joint(robot.PREFIX + j).qposadr[0] for j in robot.ARM_JOINTS])
        self.arm_dof = np.array([model.joint(robot.PREFIX + j).dofadr[0] for j in robot.ARM_JOINTS])
        self.finger_qpos = np.array([model.joint(robot.PREFIX + j).qposadr[0] for j in robot.FINGER_JOINTS])
        self.arm_act = np.array([model.actuator(robot.PREFIX + a).id for a in robot.ARM_ACTUATORS])
        self.finger_act = np.array([model.actuator(robot.PREFIX + a).id for a in robot.FINGER_ACTUATORS])
        self.tcp = model.site(robot.PREFIX + robot.TCP_SITE).id
        limits = np.array([model.joint(robot.PREFIX + j).range for j in robot.ARM_JOINTS])
        self.q_low, self.q_high = limits[:, 0] + 0.02, limits[:, 1] - 0.02
        self.ready = np.asarray(robot.READY_QPOS, dtype=float)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def solve(self, qpos: np.ndarray, target_pos: np.ndarray, target_mat: np.ndarray) -> np.ndarray:
        """Arm joint angles that put the TCP at the target pose, starting from the full `qpos`."""
        data = self.scratch
        data.qpos[:] = qpos
        q = qpos[self.arm_qpos].copy()
        for _ in range(IK_ITERATIONS):
            data.qpos[self.arm_qpos] = q
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(self.model, data)
            error = np.concatenate(
                [target_pos - data.site_xpos[self.tcp], _rotation_error(target_mat, data.site_xmat[self.tcp])]
            )
            mujoco.mj_jacSite(self.model, data, self._jacp, self._jacr, self.tcp)
            jac = np.vstack([self._jacp[:, self.arm_dof], self._jacr[:, self.arm_dof]])
            gram = jac @ jac.T + DAMPING**2 * np.eye(6)
            step = jac.T @ np.linalg.solve(gram, error)
            # Null space of the task: drift back to the ready posture without moving the TCP.
            pinv = jac.T @ np.linalg.inv(gram)
            step += (np.eye(7) - pinv @ jac) @ (NULLSPACE_GAIN * (self.ready - q))
            q = np.clip(q + np.clip(step, -MAX_JOINT_STEP, MAX_JOINT_STEP), self.q_low, self.q_high)
        return q

    def tcp_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        return data.site_xpos[self.tcp].copy(), data.site_xmat[self.tcp].reshape(3, 3).copy()


def _rotation_error(target: np.ndarray, current_flat: np.ndarray) -> np.ndarray:
    """Axis-angle vector rotating the current frame onto the target, in the base frame."""
    current = current_flat.reshape(3, 3)
    delta = target @ current.T
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, delta.flatten())
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """Rotation for extrinsic roll-pitch-yaw about the base x, y, z axes (R = Rz Ry Rx)."""
    roll, pitch, yaw = rpy
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_rpy(mat: np.ndarray) -> np.ndarray:
    """Inverse of `rpy_matrix` (extrinsic x-y-z angles), used for the state's orientation."""
    pitch = np.arcsin(np.clip(-mat[2, 0], -1.0, 1.0))
    roll = np.arctan2(mat[2, 1], mat[2, 2])
    yaw = np.arctan2(mat[1, 0], mat[0, 0])
    return np.array([roll, pitch, yaw])
