"""Task objects built from primitives: mugs, bowls, a glass and cans at real-world sizes.

Every object is a free body whose frame sits at its geometric centre, so that a spawn height of
`half_height` puts it upright on the table and its reported position is where a person would point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from expres.clients.sim.domains import ObjectStyle

BOX = mujoco.mjtGeom.mjGEOM_BOX
CYLINDER = mujoco.mjtGeom.mjGEOM_CYLINDER
CAPSULE = mujoco.mjtGeom.mjGEOM_CAPSULE
GRIPPY = (1.2, 0.01, 0.0002)  # sliding, torsional, rolling friction of graspable surfaces
CAN_DENSITY_FLOOR = 0.06  # kg of the lightest can: a real empty 330 ml can is ~15 g, full ~350 g


@dataclass(frozen=True)
class ObjectModel:
    """What the tasks and the expert need to know about a built object."""

    role: str
    body: str
    radius: float  # outer radius at the widest point (rim for bowls)
    half_height: float
    main_geoms: tuple[str, ...]  # geoms whose colour the domain sets
    label_geoms: tuple[str, ...] = ()
    wall_thickness: float = 0.0  # bowls: where the gripper pinches the rim


@dataclass(frozen=True)
class _Default:
    colour: tuple[float, float, float]
    label_colour: tuple[float, float, float] | None = None


DEFAULT_LOOK: dict[str, _Default] = {
    "mug": _Default((0.93, 0.93, 0.9)),
    "bowl": _Default((0.85, 0.35, 0.25)),
    "small_bowl": _Default((0.25, 0.55, 0.85)),
    "large_bowl": _Default((0.95, 0.8, 0.25)),
    "gray_bowl": _Default((0.55, 0.56, 0.58)),
    "gray_glass": _Default((0.5, 0.52, 0.55)),
    "pringles_can": _Default((0.8, 0.1, 0.1), (0.95, 0.85, 0.3)),
    "sevenup_can": _Default((0.1, 0.6, 0.2), (0.95, 0.95, 0.95)),
    "pepsi_can": _Default((0.1, 0.2, 0.7), (0.85, 0.1, 0.15)),
}


def colour_of(role: str, style: ObjectStyle) -> tuple[float, float, float, float]:
    return (*(style.colour or DEFAULT_LOOK[role].colour), 1.0)


def label_colour_of(role: str, style: ObjectStyle) -> tuple[float, float, float, float]:
    label = style.label_colour or DEFAULT_LOOK[role].label_colour or DEFAULT_LOOK[role].colour
    return (*label, 1.0)


def _free_body(world: mujoco.MjsBody, name: str) -> mujoco.MjsBody:
    body = world.add_body(name=name, pos=[0.0, 0.0, -1.0])
    body.add_freejoint(name=f"{name}_free")
    return body


def add_mug(world: mujoco.MjsBody, role: str, style: ObjectStyle) -> ObjectModel:
    radius, half = 0.027 * style.size_scale, 0.045 * style.size_scale * style.height_scale
    body = _free_body(world, role)
    rgba = colour_of(role, style)
    body.add_geom(
        name=f"{role}_body", type=CYLINDER, size=[radius, half, 0], rgba=rgba, mass=0.12, friction=GRIPPY
    )
    # A dark disc just below the rim reads as the opening from the camera.
    body.add_geom(
        name=f"{role}_inside",
        type=CYLINDER,
        size=[radius * 0.82, 0.001, 0],
        pos=[0, 0, half - 0.004],
        rgba=(0.25, 0.2, 0.18, 1),
        contype=0,
        conaffinity=0,
        mass=0,
    )
    # The handle points along the body's +x axis; layouts keep it away from the fingers' closing line.
    handle_x = radius + 0.012
    body.add_geom(
        name=f"{role}_handle",
        type=CAPSULE,
        fromto=[handle_x, 0, half * 0.55, handle_x, 0, -half * 0.55],
        size=[0.007, 0, 0],
        rgba=rgba,
        mass=0.02,
    )
    for sign in (1.0, -1.0):
        body.add_geom(
            name=f"{role}_handle_arm{'u' if sign > 0 else 'l'}",
            type=CAPSULE,
            fromto=[radius - 0.002, 0, sign * half * 0.55, handle_x, 0, sign * half * 0.55],
            size=[0.007, 0, 0],
            rgba=rgba,
            mass=0.005,
        )
    names = (f"{role}_body", f"{role}_handle", f"{role}_handle_armu", f"{role}_handle_arml")
    return ObjectModel(role, role, radius, half, names)


# Bowl shapes: (rim radius, height, floor radius fraction, wall count). "wide" is the unseen geometry.
_BOWL_SHAPES = {
    "bowl": {"round": (0.08, 0.045, 0.6, 18), "wide": (0.09, 0.035, 0.75, 10)},
    "small_bowl": {"round": (0.062, 0.036, 0.6, 16), "wide": (0.068, 0.03, 0.75, 10)},
    "large_bowl": {"round": (0.088, 0.05, 0.6, 20), "wide": (0.098, 0.04, 0.75, 12)},
    "gray_bowl": {"round": (0.07, 0.045, 0.6, 16), "wide": (0.08, 0.035, 0.75, 10)},
}


def add_bowl(world: mujoco.MjsBody, role: str, style: ObjectStyle) -> ObjectModel:
    rim, height, floor_fraction, walls = _BOWL_SHAPES[role][style.variant or "round"]
    rim *= style.size_scale
    height *= style.size_scale * style.height_scale
    half = height / 2
    thickness = 0.011  # a ceramic rim thick enough for a firm pinch between the finger pads
    floor_radius = rim * floor_fraction
    body = _free_body(world, role)
    rgba = colour_of(role, style)
    names = [f"{role}_floor"]
    body.add_geom(
        name=names[0],
        type=CYLINDER,
        size=[floor_radius, 0.004, 0],
        pos=[0, 0, -half + 0.004],
        rgba=rgba,
        mass=0.06,
        friction=GRIPPY,
    )
    # The wall is a ring of tilted slabs: an open bowl that a finger can go inside and pinch.
    tilt = math.atan2(rim - floor_radius, height)
    mid_radius = (rim + floor_radius) / 2
    slant = math.hypot(rim - floor_radius, height)
    chord = 2 * math.pi * (mid_radius + thickness) / walls * 0.56
    # Slabs stop 4 mm above the bottom: the floor disc alone touches the table (4 contacts, not 2 per slab).
    lift = 0.004 / 2
    for i in range(walls):
        angle = 2 * math.pi * i / walls
        quat = _quat_mul(_quat_z(angle), _quat_y(tilt))
        name = f"{role}_wall{i}"
        names.append(name)
        body.add_geom(
            name=name,
            type=BOX,
            size=[thickness / 2, chord, slant / 2 - lift],
            pos=[mid_radius * math.cos(angle), mid_radius * math.sin(angle), lift],
            quat=quat,
            rgba=rgba,
            mass=0.15 / walls,
            friction=GRIPPY,
        )
    return ObjectModel(role, role, rim, half, tuple(names), wall_thickness=thickness)


def add_glass(world: mujoco.MjsBody, role: str, style: ObjectStyle) -> ObjectModel:
    radius, half = 0.03 * style.size_scale, 0.055 * style.size_scale * style.height_scale
    body = _free_body(world, role)
    rgba = colour_of(role, style)
    # Heavy base: the glass is the landmark of the push task and must not slide when brushed.
    body.add_geom(name=f"{role}_body", type=CYLINDER, size=[radius, half, 0], rgba=rgba, mass=0.6)
    body.add_geom(
        name=f"{role}_rim",
        type=CYLINDER,
        size=[radius * 0.85, 0.001, 0],
        pos=[0, 0, half],
        rgba=(0.8, 0.82, 0.85, 1),
        contype=0,
        conaffinity=0,
        mass=0,
    )
    return ObjectModel(role, role, radius, half, (f"{role}_body",), (f"{role}_rim",))


# (radius, half height, mass). The soda cans are the slim 250 ml kind: the Panda hand opens to ~7 cm
# between its pads, too little for a 6.6 cm standard can with any clearance.
_CAN_SHAPES = {
    "pringles_can": (0.037, 0.1, 0.15),
    "sevenup_can": (0.028, 0.065, 0.12),
    "pepsi_can": (0.028, 0.065, 0.35),
}


def add_can(world: mujoco.MjsBody, role: str, style: ObjectStyle) -> ObjectModel:
    base_radius, base_half, mass = _CAN_SHAPES[role]
    radius = base_radius * style.size_scale
    half = base_half * style.size_scale * style.height_scale
    body = _free_body(world, role)
    body.add_geom(
        name=f"{role}_body",
        type=CYLINDER,
        size=[radius, half, 0],
        rgba=colour_of(role, style),
        mass=max(mass * style.size_scale**3, CAN_DENSITY_FLOOR),
        friction=GRIPPY,
    )
    # The printed label: a band slightly proud of the body, visual only.
    body.add_geom(
        name=f"{role}_label",
        type=CYLINDER,
        size=[radius + 0.0008, half * 0.45, 0],
        pos=[0, 0, half * 0.1],
        rgba=label_colour_of(role, style),
        contype=0,
        conaffinity=0,
        mass=0,
    )
    body.add_geom(
        name=f"{role}_lid",
        type=CYLINDER,
        size=[radius * 0.9, 0.0015, 0],
        pos=[0, 0, half],
        rgba=(0.75, 0.75, 0.78, 1),
        contype=0,
        conaffinity=0,
        mass=0,
    )
    return ObjectModel(role, role, radius, half, (f"{role}_body",), (f"{role}_label",))


def add_distractor(world: mujoco.MjsBody, index: int, size: float, rgba: tuple[float, ...]) -> ObjectModel:
    name = f"distractor{index}"
    body = _free_body(world, name)
    shape = (BOX, CYLINDER)[index % 2]
    dims = [size, size, size] if shape == BOX else [size, size, 0]
    body.add_geom(name=f"{name}_geom", type=shape, size=dims, rgba=rgba, mass=0.05)
    return ObjectModel(name, name, size * 1.42, size, (f"{name}_geom",))


BUILDERS = {
    "mug": add_mug,
    "bowl": add_bowl,
    "small_bowl": add_bowl,
    "large_bowl": add_bowl,
    "gray_bowl": add_bowl,
    "gray_glass": add_glass,
    "pringles_can": add_can,
    "sevenup_can": add_can,
    "pepsi_can": add_can,
}


def _quat_z(angle: float) -> list[float]:
    return [math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]


def _quat_y(angle: float) -> list[float]:
    return [math.cos(angle / 2), 0.0, math.sin(angle / 2), 0.0]


def _quat_mul(a: list[float], b: list[float]) -> list[float]:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    return out.tolist()
