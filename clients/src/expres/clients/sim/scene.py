"""The tabletop scene: table, backdrop, lights, cameras, the Panda and one task's objects.

`build_scene` compiles the structure a (task, domain) pair needs; `apply_appearance` writes the domain's
non-structural looks (colours, lights, camera offset, reflectance) into a compiled model, so switching
between domains that share a structure costs no recompile.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from expres.clients.sim import robot
from expres.clients.sim.domains import DomainSpec, Surface
from expres.clients.sim.objects import BUILDERS, ObjectModel, add_distractor, colour_of, label_colour_of
from expres.clients.sim.textures import texture_rgb

TABLE_TOP_Z = 0.0  # the robot base stands on the table top, so base frame z = 0 is the table surface
TABLE_CENTRE = (0.45, 0.0)
TABLE_HALF = (0.6, 0.6)
PHYSICS_TIMESTEP = 0.004

# Nominal third-person camera: in front of the robot, above the far table edge, looking back at the
# workspace so that the objects fill most of the frame.
CAMERA_POS = (1.1, -0.3, 0.52)
CAMERA_LOOKAT = (0.52, 0.0, 0.06)
WRIST_CAMERA = robot.PREFIX + "wrist"  # lives on the hand, so it carries the arm's prefix
FRONT_CAMERA = "front"


@dataclass(frozen=True)
class Scene:
    model: mujoco.MjModel
    objects: dict[str, ObjectModel]  # task objects by role
    distractors: tuple[ObjectModel, ...]
    camera_pos: np.ndarray
    camera_quat: np.ndarray


def look_at_quat(pos: Sequence[float], target: Sequence[float]) -> np.ndarray:
    """Camera quaternion (w, x, y, z) that looks from `pos` at `target` with world z up in the image."""
    forward = np.asarray(target, dtype=float) - np.asarray(pos, dtype=float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    # MuJoCo cameras look along their -z axis with +y up.
    matrix = np.stack([right, up, -forward], axis=1)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, matrix.flatten())
    return quat


def build_scene(roles: Sequence[str], domain: DomainSpec, image_size: int, wrist_camera: bool) -> Scene:
    spec = mujoco.MjSpec()
    spec.modelname = "expres_tabletop"
    spec.option.timestep = PHYSICS_TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 5.0  # stiffer friction cone: grasped objects do not creep out of the fingers
    spec.visual.global_.offwidth = image_size
    spec.visual.global_.offheight = image_size
    spec.visual.quality.shadowsize = 2048
    spec.visual.quality.offsamples = 0
    world = spec.worldbody

    _add_surface_material(spec, "table", domain.table, repeat_scale=1.0)
    _add_surface_material(spec, "background", domain.background, repeat_scale=1.0)
    world.add_geom(
        name="table_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        material="table_mat",
        size=[TABLE_HALF[0], TABLE_HALF[1], 0.02],
        pos=[TABLE_CENTRE[0], TABLE_CENTRE[1], TABLE_TOP_Z - 0.02],
        contype=0,
        conaffinity=0,
    )
    # Objects touch the table through a plane at its surface: plane contacts are analytic, where a
    # box against cylinders goes through the general convex collider and cost a third of each step.
    # The trade-off: an object pushed past the table edge (0.6 m beyond the workspace) would not fall.
    world.add_geom(
        name="table_surface",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[TABLE_HALF[0], TABLE_HALF[1], 0.1],
        pos=[TABLE_CENTRE[0], TABLE_CENTRE[1], TABLE_TOP_Z],
        friction=(0.8, 0.005, 0.0001),
        group=robot.GROUP_HIDDEN,
    )
    # Floor and a backdrop behind the robot: the background the camera sees past the table.
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        material="background_mat",
        size=[4, 4, 0.1],
        pos=[0, 0, -0.75],
        contype=0,
        conaffinity=0,
    )
    world.add_geom(
        name="backdrop",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        material="background_mat",
        size=[0.02, 2.0, 1.2],
        pos=[-0.45, 0, 0.2],
        contype=0,
        conaffinity=0,
    )
    for i in range(len(domain.lighting.lights)):
        world.add_light(name=f"light{i}", pos=[0, 0, 2], dir=[0, 0, -1])

    camera_quat = look_at_quat(CAMERA_POS, CAMERA_LOOKAT)
    world.add_camera(name=FRONT_CAMERA, pos=list(CAMERA_POS), quat=camera_quat.tolist(), fovy=45.0)

    arm = robot.panda_spec()
    hand = arm.body(robot.HAND_BODY)
    hand.add_site(
        name=robot.TCP_SITE, pos=[0, 0, robot.TCP_OFFSET], quat=list(robot.TCP_QUAT), size=[0.005, 0, 0]
    )
    if wrist_camera:
        # Behind the fingers, looking along them, as the RealSense on a Panda hand does.
        hand.add_camera(
            name=WRIST_CAMERA.removeprefix(robot.PREFIX),
            pos=[0.05, 0.0, 0.11],
            quat=list(robot.WRIST_CAMERA_QUAT),
            fovy=70.0,
        )
    world.add_frame().attach_body(arm.body("panda0_link0"), robot.PREFIX, "")

    objects = {role: BUILDERS[role](world, role, domain.style(role)) for role in roles}
    distractors = tuple(
        add_distractor(
            world,
            i,
            domain.distractors.size,
            (*domain.distractors.colours[i % len(domain.distractors.colours)], 1.0),
        )
        for i in range(domain.distractors.count)
    )
    # The base link rests on the table: their contact is permanent and would only cost solver time.
    spec.add_exclude(bodyname1="world", bodyname2=robot.PREFIX + "panda0_link0")
    spec.add_exclude(bodyname1="world", bodyname2=robot.PREFIX + "panda0_link1")
    model = spec.compile()
    scene = Scene(model, objects, distractors, np.asarray(CAMERA_POS, dtype=float), camera_quat)
    apply_appearance(scene, domain)
    return scene


def _add_surface_material(spec: mujoco.MjSpec, name: str, surface: Surface, repeat_scale: float) -> None:
    pattern = texture_rgb(surface)
    material = spec.add_material(name=f"{name}_mat")
    if pattern is not None:
        texture = spec.add_texture(
            name=f"{name}_tex",
            type=mujoco.mjtTexture.mjTEXTURE_2D,
            width=pattern.shape[1],
            height=pattern.shape[0],
            nchannel=3,
        )
        texture.data = pattern.tobytes()
        material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{name}_tex"
        material.texrepeat = [surface.texture_repeat * repeat_scale] * 2
        material.texuniform = True


def apply_appearance(scene: Scene, domain: DomainSpec) -> None:
    """Write the domain's colours, lights, camera pose and surface finish into the compiled model."""
    model = scene.model
    for name, surface in (("table", domain.table), ("background", domain.background)):
        material = model.material(f"{name}_mat")
        textured = surface.texture != "plain"
        # A texture already holds its colours; the material tints it only when untextured.
        material.rgba[:] = (1.0, 1.0, 1.0, 1.0) if textured else (*surface.colour, 1.0)
        material.reflectance[0] = surface.reflectance
        material.specular[0] = surface.specular
        material.shininess[0] = surface.shininess
    model.vis.headlight.ambient[:] = domain.lighting.ambient
    model.vis.headlight.diffuse[:] = domain.lighting.headlight
    model.vis.headlight.specular[:] = (0.0, 0.0, 0.0)
    for i, light in enumerate(domain.lighting.lights):
        handle = model.light(f"light{i}")
        handle.pos[:] = light.pos
        direction = np.asarray(light.direction, dtype=float)
        handle.dir[:] = direction / np.linalg.norm(direction)
        handle.diffuse[:] = light.diffuse
        handle.specular[:] = light.specular
        handle.castshadow[0] = light.cast_shadow
    for role, obj in scene.objects.items():
        style = domain.style(role)
        for geom in obj.main_geoms:
            model.geom(geom).rgba[:] = colour_of(role, style)
        for geom in obj.label_geoms:
            model.geom(geom).rgba[:] = label_colour_of(role, style)
    for i, obj in enumerate(scene.distractors):
        colours = domain.distractors.colours
        model.geom(obj.main_geoms[0]).rgba[:] = (*colours[i % len(colours)], 1.0)
    camera = model.camera(FRONT_CAMERA)
    camera.pos[:] = scene.camera_pos + np.asarray(domain.camera.pos_offset)
    camera.quat[:] = _offset_camera_quat(scene.camera_quat, domain)
    camera.fovy[0] = domain.camera.fovy


def _offset_camera_quat(nominal: np.ndarray, domain: DomainSpec) -> np.ndarray:
    """Pan about world z, then tilt and roll about the camera's own x and z axes."""
    cam = domain.camera
    pan = _axis_quat((0.0, 0.0, 1.0), math.radians(cam.pan_deg))
    tilt = _axis_quat((1.0, 0.0, 0.0), math.radians(cam.tilt_deg))
    roll = _axis_quat((0.0, 0.0, 1.0), math.radians(cam.roll_deg))
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, pan, nominal)
    local = np.zeros(4)
    mujoco.mju_mulQuat(local, tilt, roll)
    result = np.zeros(4)
    mujoco.mju_mulQuat(result, out, local)
    return result


def _axis_quat(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=float), angle)
    return quat
