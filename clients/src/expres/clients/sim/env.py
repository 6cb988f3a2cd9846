"""`expres/FrankaTabletop-v0`: the Panda tabletop as a gymnasium environment.

Action (7,): `[dx, dy, dz, droll, dpitch, dyaw, gripper]`, a relative end-effector command in the robot
base frame applied to the measured TCP pose (metres and radians per control step; rotations are extrinsic
about the base axes), and the gripper command in [-1 open, +1 closed]. Values outside
`ACTION_LOW..ACTION_HIGH` are clipped; non-finite values raise `ValueError`.

Observation: `image` (H, W, 3) uint8 from the third-person camera, optional `wrist_image`, and `state`
(float32, laid out by `STATE_LAYOUT`). Reward is 1.0 on the step that succeeds; the episode terminates on
success and is truncated at `t_max` control steps.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from expres.clients.sim import robot
from expres.clients.sim.control import ArmKinematics, matrix_rpy, rpy_matrix
from expres.clients.sim.domains import DomainSpec, load_domain
from expres.clients.sim.layout import sample_layout
from expres.clients.sim.render import RENDER_QUALITIES, CameraRenderer, RenderQuality
from expres.clients.sim.scene import (
    FRONT_CAMERA,
    TABLE_TOP_Z,
    WRIST_CAMERA,
    Scene,
    apply_appearance,
    build_scene,
)
from expres.clients.sim.tasks import Task, get_task
from expres.clients.sim.world import WorldReader, WorldState

ENV_ID = "expres/FrankaTabletop-v0"
ACTION_LOW = np.array([-0.05, -0.05, -0.05, -0.25, -0.25, -0.25, -1.0], dtype=np.float32)
ACTION_HIGH = -ACTION_LOW
STATE_LAYOUT: dict[str, slice] = {
    "ee_pos": slice(0, 3),  # TCP position, base frame, m
    "ee_quat": slice(3, 7),  # TCP orientation (w, x, y, z), identity = pointing down; w >= 0
    "ee_rpy": slice(7, 10),  # the same orientation as extrinsic roll, pitch, yaw, rad
    "gripper": slice(10, 11),  # finger opening, 0 closed .. 1 fully open
    "joint_pos": slice(11, 18),  # the seven arm joint angles, rad
}
STATE_DIM = 18
# The TCP is kept inside this box (base frame) so that no command drives the fingers into the table.
WORKSPACE_LOW = np.array([0.2, -0.45, TABLE_TOP_Z + 0.05])
WORKSPACE_HIGH = np.array([0.85, 0.45, 0.55])
HOME_JITTER = 0.015  # m of random start offset of the TCP, per axis


class FrankaTabletopEnv(gym.Env[dict[str, np.ndarray], np.ndarray]):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task: str = "place_mug_in_bowl",
        domain: str | Path | DomainSpec = "source",
        image_size: int = 224,
        seed: int | None = None,
        wrist_camera: bool = False,
        render_quality: RenderQuality = "fast",
        control_hz: float = 10.0,
        physics_substeps: int | None = None,
        t_max: int = 100,
        render_mode: str | None = "rgb_array",
    ) -> None:
        self.task: Task = get_task(task)
        self.domain = load_domain(domain)
        _check_positive_int("image_size", image_size, 16, 1024)
        _check_positive_int("t_max", t_max, 1, 100_000)
        if not (0.5 <= control_hz <= 100.0):
            raise ValueError(f"control_hz must be in [0.5, 100], got {control_hz}")
        if render_quality not in RENDER_QUALITIES:
            raise ValueError(
                f"render_quality must be one of {list(RENDER_QUALITIES)}, got {render_quality!r}"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.image_size = image_size
        self.wrist_camera = wrist_camera
        self.render_quality: RenderQuality = render_quality
        self.render_mode = render_mode
        self.t_max = t_max
        self.control_hz = control_hz
        self._requested_substeps = physics_substeps
        self._seed = seed
        self._seed_used = False
        self._renderer: CameraRenderer | None = None
        self._build(self.domain)

        image = spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
        observation: dict[str, spaces.Space[Any]] = {
            "image": image,
            "state": spaces.Box(-np.inf, np.inf, (STATE_DIM,), dtype=np.float32),
        }
        if wrist_camera:
            observation["wrist_image"] = image
        self.observation_space = spaces.Dict(observation)  # type: ignore[assignment]
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        self._step_count = 0
        self._world: WorldState | None = None
        self._last_obs: dict[str, np.ndarray] | None = None

    # --- construction ------------------------------------------------------------------------------------
    def _build(self, domain: DomainSpec) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.scene: Scene = build_scene(self.task.roles, domain, self.image_size, self.wrist_camera)
        self.model = self.scene.model
        timestep = self.model.opt.timestep
        self.substeps = self._requested_substeps or max(1, round(1.0 / (self.control_hz * timestep)))
        _check_positive_int("physics_substeps", self.substeps, 1, 10_000)
        self.data = mujoco.MjData(self.model)
        self.kinematics = ArmKinematics(self.model)
        self.reader = WorldReader(self.model, self.kinematics, self.scene.objects)
        self._home_qpos = self._solve_home()
        self._structure = domain.structure_key()

    def _solve_home(self) -> np.ndarray:
        qpos = self.model.qpos0.copy()
        qpos[self.kinematics.arm_qpos] = robot.READY_QPOS
        target = np.asarray(robot.HOME_TCP, dtype=float)
        for _ in range(5):
            qpos[self.kinematics.arm_qpos] = self.kinematics.solve(qpos, target, np.eye(3))
        return qpos[self.kinematics.arm_qpos].copy()

    def set_domain(self, domain: str | Path | DomainSpec) -> None:
        """Switch domains: in place when only looks differ, by recompiling when the structure differs."""
        spec = load_domain(domain)
        if spec.structure_key() != self._structure:
            self._build(spec)
        else:
            apply_appearance(self.scene, spec)
        self.domain = spec

    # --- gymnasium API -----------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if seed is None and not self._seed_used:
            seed = self._seed  # the constructor's seed applies to the first reset only
        self._seed_used = True
        super().reset(seed=seed)
        options = dict(options or {})
        if "domain" in options:
            self.set_domain(options.pop("domain"))
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; expected only 'domain'")
        model, data = self.model, self.data
        mujoco.mj_resetData(model, data)
        rng = self.np_random
        layout = sample_layout(self.task, self.scene, self.domain, rng)
        for body_name, (pos, quat) in layout.items():
            joint = model.body(body_name).jntadr[0]
            address = model.jnt_qposadr[joint]
            data.qpos[address : address + 3] = pos
            data.qpos[address + 3 : address + 7] = quat
        self._place_arm(rng)
        mujoco.mj_forward(model, data)
        # Let the objects settle onto the table with the arm held still, so step 0 is at rest.
        mujoco.mj_step(model, data, nstep=25)
        self._step_count = 0
        return self._observe()

    def _place_arm(self, rng: np.random.Generator) -> None:
        kin, data = self.kinematics, self.data
        start = np.asarray(robot.HOME_TCP) + rng.uniform(-HOME_JITTER, HOME_JITTER, size=3)
        data.qpos[kin.arm_qpos] = self._home_qpos
        data.qpos[kin.arm_qpos] = kin.solve(data.qpos, start, np.eye(3))
        data.qpos[kin.finger_qpos] = robot.FINGER_OPEN
        data.ctrl[kin.arm_act] = data.qpos[kin.arm_qpos]
        data.ctrl[kin.finger_act] = robot.FINGER_OPEN

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._world is None:
            raise RuntimeError("call reset() before step()")
        obs, info = self._observe(self.advance(_validated_action(action)))
        success = bool(info["success"])
        truncated = not success and self._step_count >= self.t_max
        return obs, float(success), success, truncated, info

    def advance(self, command: np.ndarray) -> WorldState:
        """Control and physics of one step, without rendering: what `step` does before it observes."""
        kin, data = self.kinematics, self.data
        base_pos, base_mat = self.reader.base_pose(data)
        world = self.world
        target_pos = np.clip(world.ee_pos + command[:3], WORKSPACE_LOW, WORKSPACE_HIGH)
        target_mat = rpy_matrix(command[3:6]) @ world.ee_mat
        data.ctrl[kin.arm_act] = kin.solve(data.qpos, base_pos + base_mat @ target_pos, base_mat @ target_mat)
        closure = (command[6] + 1.0) / 2.0  # 0 open .. 1 closed
        data.ctrl[kin.finger_act] = robot.FINGER_OPEN + closure * (robot.FINGER_SQUEEZE - robot.FINGER_OPEN)
        mujoco.mj_step(self.model, data, nstep=self.substeps)
        self._step_count += 1
        self._world = self.reader.read(data, self._step_count)
        return self._world

    def render(self) -> np.ndarray | None:
        if self.render_mode is None or self._last_obs is None:
            return None
        return self._last_obs["image"].copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # --- observation -------------------------------------------------------------------------------------
    @property
    def world(self) -> WorldState:
        if self._world is None:
            raise RuntimeError("call reset() first")
        return self._world

    def observe(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The observation and info of the current state, without stepping: where another driver (an
        operator taking over) picks up the episode that `step` left."""
        return self._observe(self.world)

    def expert_action(self) -> np.ndarray:
        """The scripted expert's clean action for the current state."""
        return np.clip(self.task.expert(self.world), ACTION_LOW, ACTION_HIGH).astype(np.float32)

    def _observe(self, world: WorldState | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if world is None:
            world = self.reader.read(self.data, self._step_count)
        self._world = world
        obs = {"image": self._render(FRONT_CAMERA), "state": self._state(world)}
        if self.wrist_camera:
            obs["wrist_image"] = self._render(WRIST_CAMERA)
        self._last_obs = obs
        success = self.task.is_success(world, self.t_max)
        info = {
            "task": self.task.name,
            "domain": self.domain.name,
            "instruction": self.task.instruction,
            "success": success,
            "step": self._step_count,
            "object_positions": np.stack([world.objects[r].pos for r in self.task.roles]).astype(np.float32),
            "expert_action": self.expert_action(),
            "goal_distance": self.task.goal_distance(world),
            "grip_force": world.grip_force(self.task.goal_role),
        }
        return obs, info

    def _render(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            self._renderer = CameraRenderer(self.model, self.image_size, self.image_size, self.render_quality)
        return self._renderer.render(self.data, camera)

    def _state(self, world: WorldState) -> np.ndarray:
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, world.ee_mat.flatten())
        if quat[0] < 0:
            quat = -quat
        state = np.concatenate(
            [
                world.ee_pos,
                quat,
                matrix_rpy(world.ee_mat),
                [world.gripper_width / (2 * robot.FINGER_OPEN)],
                self.data.qpos[self.kinematics.arm_qpos],
            ]
        )
        return state.astype(np.float32)


def _validated_action(action: np.ndarray) -> np.ndarray:
    array = np.asarray(action, dtype=np.float64)
    if array.shape != (7,):
        raise ValueError(
            f"action must have shape (7,) [dx, dy, dz, droll, dpitch, dyaw, gripper], got {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        bad = [
            name
            for name, value in zip(
                ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"), array, strict=True
            )
            if not np.isfinite(value)
        ]
        raise ValueError(f"action has non-finite values in {bad}: {array.tolist()}")
    return np.clip(array, ACTION_LOW, ACTION_HIGH)


def _check_positive_int(name: str, value: int, low: int, high: int) -> None:
    if not isinstance(value, int | np.integer) or isinstance(value, bool) or not (low <= value <= high):
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")


gym.register(id=ENV_ID, entry_point="expres.clients.sim.env:FrankaTabletopEnv", max_episode_steps=None)
