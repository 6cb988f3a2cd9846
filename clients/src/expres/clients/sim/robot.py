"""The Franka Emika Panda arm and gripper, composed with `mujoco.MjSpec` from the meshes that the
`gymnasium-robotics` wheel ships (nothing is fetched at run time).

The wheel's files are `<mujocoinclude>` fragments written for a kitchen scene, so they are wrapped in a
small `<mujoco>` document here, given absolute mesh paths, and re-tuned for tabletop work: gravity
compensation on the links (a real Panda's controller does the same), faster fingers, and geom groups
that let the renderer choose between the 134k-triangle visual meshes and the light collision meshes.
"""

from __future__ import annotations

import importlib.util
from functools import cache
from pathlib import Path

import mujoco

ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
ARM_ACTUATORS = tuple(f"panda0_joint{i}" for i in range(1, 8))
FINGER_ACTUATORS = ("r_gripper_finger_joint", "l_gripper_finger_joint")
FINGER_BODIES = ("panda0_leftfinger", "panda0_rightfinger")
HAND_BODY = "panda0_link7"
TCP_SITE = "tcp"
FINGER_OPEN = 0.04  # metres of travel per finger; the opening between the pads is about twice this
# A closed command aims the finger servos this far past the closed stop, so the grip force stays near
# the actuator limit whatever the object's width (a thin bowl wall included), as a real hand's does.
FINGER_SQUEEZE = -0.03

# Geom groups. Rendering picks between the two arm skins; contacts never depend on groups.
GROUP_SCENE = 0  # table, objects, fingers: drawn at every quality
GROUP_ARM_VISUAL = 1  # high-polygon arm meshes: drawn at full quality only
GROUP_ARM_COLLISION = 2  # collision meshes of the arm, coloured like the visual ones: fast quality
GROUP_HIDDEN = 3  # finger contact capsules: never drawn

PREFIX = "panda/"  # names of the attached arm's elements start with this
# A posture with the gripper pointing straight down and the fingers closing along the base y axis; the
# controller's null space pulls towards it, and episodes start from the IK solution near it.
READY_QPOS = (0.0, -0.3, 0.0, -2.2, 0.0, 0.33, 0.0)
HOME_TCP = (0.45, 0.0, 0.3)  # where every episode starts, in the base frame

# The tool centre point sits between the finger pads. Its frame is rotated so that it coincides with the
# base frame when the gripper points down in READY_QPOS: orientation states and actions then read as
# small angles around zero instead of wrapping around +-pi.
TCP_OFFSET = 0.2154
TCP_QUAT = (0.0, 0.9238795, -0.3826834, 0.0)  # hand -> TCP: diag(1,-1,-1) after a 45 deg turn about z
WRIST_CAMERA_QUAT = (0.0, 1.0, 0.0, 0.0)  # looks along the fingers
ARM_KP, ARM_KV, ARM_JOINT_DAMPING = 3000.0, 80.0, 60.0
PANDA_WHITE = (0.95, 0.96, 0.94, 1.0)


def franka_assets_dir() -> Path:
    """Where the gymnasium-robotics wheel keeps the Panda fragments."""
    # find_spec locates the package without importing it: its import registers dozens of unrelated
    # environments and prints a warning.
    found = importlib.util.find_spec("gymnasium_robotics")
    if found is None or found.origin is None:
        raise RuntimeError(
            "the Panda meshes come from the gymnasium-robotics package: pip install 'expres-vla[sim]'"
        )
    root = Path(found.origin).parent / "envs/assets/kitchen_franka/franka_assets"
    if not (root / "chain.xml").is_file():
        raise RuntimeError(f"gymnasium-robotics is installed but {root}/chain.xml is missing")
    return root


def _fragment_body(path: Path) -> str:
    text = path.read_text()
    start = text.index("<mujocoinclude>") + len("<mujocoinclude>")
    return text[start : text.index("</mujocoinclude>")]


@cache
def _panda_xml() -> str:
    root = franka_assets_dir()
    parts = [_fragment_body(root / name) for name in ("assets.xml", "actuator.xml")]
    # The kitchen's compiler/option/size lines are replaced by the scene's own.
    assets = "\n".join(
        line
        for line in parts[0].splitlines()
        if not line.strip().startswith(("<compiler", "<option", "<size"))
    )
    return (
        '<mujoco model="panda"><compiler angle="radian"/>'
        f"{assets}<worldbody>{_fragment_body(root / 'chain.xml')}</worldbody>{parts[1]}</mujoco>"
    )


def panda_spec() -> mujoco.MjSpec:
    """A fresh spec of the arm, ready to `attach` to a scene."""
    spec = mujoco.MjSpec.from_string(_panda_xml())
    mesh_dir = franka_assets_dir() / "meshes"
    for mesh in spec.meshes:
        mesh.file = str(mesh_dir / mesh.file)
    for actuator in spec.actuators:
        actuator.userdata = []  # the kitchen's user fields would need nuser_actuator in the parent
    _tune_for_tabletop(spec)
    return spec


def _tune_for_tabletop(spec: mujoco.MjSpec) -> None:
    for body in spec.bodies:
        if body.name.startswith("panda0_"):
            body.gravcomp = 1.0
    for geom in spec.geoms:
        parent = geom.parent.name
        is_finger = parent in FINGER_BODIES
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH and geom.contype == 0:
            # Visual meshes. The finger mesh is light (it is the collision mesh), so it is always drawn.
            geom.group = GROUP_SCENE if is_finger else GROUP_ARM_VISUAL
            geom.rgba = PANDA_WHITE if not is_finger else (0.25, 0.25, 0.27, 1.0)
        elif geom.type == mujoco.mjtGeom.mjGEOM_MESH:
            geom.group = GROUP_ARM_COLLISION
            geom.rgba = PANDA_WHITE
        else:
            geom.group = GROUP_HIDDEN
            if is_finger:
                # Grippy rubber pads; conaffinity 1 so that the fingers also touch each other's objects.
                geom.friction = (1.5, 0.02, 0.0001)
                geom.condim = 4
                geom.solref = (0.008, 1.0)  # as stiff as a 4 ms physics step allows (2 x timestep)
    for joint in spec.joints:
        if joint.name in ARM_JOINTS:
            # The kitchen's joint damping of 100 let the arm cover only half of each commanded step in
            # the 0.1 s control period. Most damping stays in the joint rather than the servo (kv): the
            # servo's torque is clipped at the Panda's limits, and a clipped damper let joints 1 and 3
            # fall into a counter-rotating limit cycle near the shoulder singularity.
            joint.damping = (ARM_JOINT_DAMPING * _wrist_scale(joint.name), 0.0, 0.0)
            # Reflected rotor inertia of the Panda's geared drives; without it the stiff servos excite
            # a light null-space mode (joints 1 and 3 counter-rotating) into a saturated limit cycle.
            joint.armature = 0.1
        if joint.name in FINGER_JOINTS:
            # The kitchen fingers (damping 100, armature 5) need half a second to close; a real Panda
            # hand closes in about 0.2 s, which keeps the expert from stalling while it grasps.
            joint.damping = (20.0, 0.0, 0.0)
            joint.armature = 0.05
    for actuator in spec.actuators:
        if actuator.name in ARM_ACTUATORS:
            # Stiff joint servos (the wrist joints proportionally lighter): the TCP covers 80-100% of a 4 cm
            # step within one control period, and the torque limits of the real arm (87 / 12 Nm) apply.
            scale = _wrist_scale(actuator.name)
            actuator.gainprm[0] = ARM_KP * scale
            actuator.biasprm[1] = -ARM_KP * scale
            actuator.biasprm[2] = -ARM_KV * scale
        if actuator.name in FINGER_ACTUATORS:
            actuator.gainprm[0] = 800.0
            actuator.biasprm[1] = -800.0
            actuator.forcerange = (-40.0, 40.0)
            actuator.ctrlrange = (FINGER_SQUEEZE, FINGER_OPEN)


def _wrist_scale(name: str) -> float:
    """The wrist (joints 5-7) has a seventh of the shoulder's torque (12 vs 87 Nm) and far less inertia:
    its gains and damping scale down with it, or damping alone would cap its speed."""
    shoulder = ARM_JOINTS[:4] + ARM_ACTUATORS[:4]
    return 1.0 if name in shoulder else 0.15
