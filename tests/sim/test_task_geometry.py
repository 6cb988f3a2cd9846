"""The tasks' goal, grasp and push geometry pinned on hand-made world states (no simulator): every helper
of clients/src/expres/clients/sim/tasks.py against values computed by hand, and the success rule's force term for a task
that expects a non-zero force."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from expres.clients.sim import tasks
from expres.clients.sim.world import ObjectPose, WorldState

ABS = 1e-12


def pose(pos: tuple[float, float, float], radius: float, half_height: float, mat=None) -> ObjectPose:
    model = SimpleNamespace(radius=radius, half_height=half_height)
    return ObjectPose(model=model, pos=np.array(pos, dtype=float), mat=np.eye(3) if mat is None else mat)


def world(step: int = 10, forces: dict | None = None, **objects: ObjectPose) -> WorldState:
    return WorldState(
        step=step,
        ee_pos=np.zeros(3),
        ee_mat=np.eye(3),
        gripper_width=0.08,
        objects=objects,
        finger_forces=forces or {},
    )


def test_resting_inside_puts_the_inner_object_on_the_bowl_floor() -> None:
    # floor top = bowl centre z - bowl half height + 8 mm; the inner centre one half height above it
    state = world(
        mug=pose((0.5, -0.1, 0.05), 0.04, 0.05),
        bowl=pose((0.6, 0.13, 0.04), 0.08, 0.03),
    )
    expected = [0.6, 0.13, 0.04 - 0.03 + 0.008 + 0.05]
    np.testing.assert_allclose(tasks._resting_inside(state, "mug", "bowl"), expected, rtol=0, atol=ABS)
    np.testing.assert_allclose(tasks._mug_goal(state), expected, rtol=0, atol=ABS)


def test_stack_goal_is_the_small_bowl_resting_in_the_large_one() -> None:
    state = world(
        small_bowl=pose((0.52, -0.14, 0.02), 0.05, 0.02),
        large_bowl=pose((0.58, 0.12, 0.035), 0.08, 0.035),
    )
    expected = [0.58, 0.12, 0.035 - 0.035 + 0.008 + 0.02]
    np.testing.assert_allclose(tasks._stack_goal(state), expected, rtol=0, atol=ABS)


def test_beside_stands_the_mover_on_its_own_side_of_the_anchor() -> None:
    # mover - anchor = (-0.3, -0.4), norm 0.5: unit (-0.6, -0.8); standoff 0.05 + 0.03 + 0.02 = 0.1
    state = world(
        glass=pose((0.6, 0.4, 0.07), 0.05, 0.07),
        bowl=pose((0.3, 0.0, 0.025), 0.03, 0.025),
    )
    expected = [0.6 - 0.06, 0.4 - 0.08, 0.025]
    np.testing.assert_allclose(tasks._beside(state, "bowl", "glass", 0.02), expected, rtol=0, atol=ABS)


@pytest.mark.parametrize("offset", [0.0, 1e-6])
def test_beside_falls_back_to_minus_y_when_the_objects_coincide(offset: float) -> None:
    # Centres at most 1e-6 apart (the bound itself included): the mover goes to the anchor's -y side.
    state = world(
        glass=pose((0.0, 0.0, 0.07), 0.05, 0.07),
        bowl=pose((offset, 0.0, 0.025), 0.03, 0.025),
    )
    expected = [0.0, -(0.05 + 0.03 + 0.02), 0.025]
    np.testing.assert_allclose(tasks._beside(state, "bowl", "glass", 0.02), expected, rtol=0, atol=ABS)


def test_grasp_points_are_above_the_centre_and_on_the_rim() -> None:
    state = world(
        mug=pose((0.5, -0.1, 0.05), 0.04, 0.05),
        small_bowl=pose((0.52, -0.14, 0.02), 0.05, 0.02),
    )
    np.testing.assert_allclose(
        tasks._body_grasp("mug", 0.35)(state), [0.5, -0.1, 0.05 + 0.35 * 0.05], rtol=0, atol=ABS
    )
    # one finger each side of the +y wall (radius - 1 cm), 2.2 cm above the rim
    np.testing.assert_allclose(
        tasks._rim_grasp("small_bowl")(state),
        [0.52, -0.14 + 0.05 - 0.01, 0.02 + 0.02 + 0.022],
        rtol=0,
        atol=ABS,
    )


def test_near_is_strictly_within_the_tolerance_of_the_goal() -> None:
    def goal(state: WorldState) -> np.ndarray:
        return state.objects["bowl"].pos + np.array([0.0, 0.0, 0.25])

    placed = tasks._near(goal, "mug", 0.5)
    bowl = pose((1.0, 2.0, 0.0), 0.08, 0.03)
    at = world(mug=pose((1.0, 2.0, 0.75), 0.04, 0.05), bowl=bowl)  # 0.5 from the goal: not within
    inside = world(mug=pose((1.0, 2.0, 0.7), 0.04, 0.05), bowl=bowl)
    assert (placed(at), placed(inside)) == (False, True)


def test_push_bowl_goal_direction_and_remaining_distance() -> None:
    # glass - bowl = (0.3, 0.4): unit (0.6, 0.8). Goal: PUSH_GAP (2 cm) short of touching the glass.
    state = world(
        gray_bowl=pose((0.3, 0.0, 0.025), 0.06, 0.025),
        gray_glass=pose((0.6, 0.4, 0.05), 0.035, 0.05),
    )
    standoff = 0.035 + 0.06 + 0.02
    assert tasks.PUSH_GAP == 0.02
    np.testing.assert_allclose(tasks._towards_glass(state), [0.6, 0.8], rtol=0, atol=ABS)
    np.testing.assert_allclose(
        tasks._bowl_goal(state), [0.6 - 0.6 * standoff, 0.4 - 0.8 * standoff, 0.025], rtol=0, atol=ABS
    )
    assert tasks._bowl_remaining(state) == pytest.approx(0.5 - standoff, abs=ABS)


def test_towards_glass_is_zero_when_bowl_and_glass_coincide() -> None:
    state = world(
        gray_bowl=pose((0.3, 0.1, 0.025), 0.06, 0.025),
        gray_glass=pose((0.3, 0.1, 0.05), 0.035, 0.05),
    )
    np.testing.assert_array_equal(tasks._towards_glass(state), [0.0, 0.0])


@pytest.mark.parametrize(
    ("half_height", "expected"),
    [(0.04, 0.3 * 0.08 + 0.045), (0.01, 0.008 + 0.045)],  # 30 % of the height, at least 8 mm
)
def test_bowl_push_height(half_height: float, expected: float) -> None:
    state = world(gray_bowl=pose((0.3, 0.0, half_height), 0.06, half_height))
    assert tasks._bowl_push_height(state) == pytest.approx(expected, abs=ABS)


def test_knock_over_tracks_the_lid_and_strikes_at_three_quarters_height() -> None:
    # The can tilted about y: its axis (0.6, 0, 0.8); lid = centre + axis * half height.
    mat = np.array([[0.8, 0.0, 0.6], [0.0, 1.0, 0.0], [-0.6, 0.0, 0.8]])
    state = world(pringles_can=pose((0.6, 0.1, 0.05), 0.03, 0.05, mat))
    lid = [0.6 + 0.6 * 0.05, 0.1, 0.05 + 0.8 * 0.05]
    np.testing.assert_allclose(tasks._can_top(state), lid, rtol=0, atol=ABS)
    np.testing.assert_allclose(tasks._fallen_goal(state), [lid[0], lid[1], 0.03], rtol=0, atol=ABS)
    assert tasks._push_height(state) == pytest.approx(1.5 * 0.05 + 0.045, abs=ABS)
    # The task measures its goal distance from the lid (goal_point), not from the centre.
    assert tasks.KNOCK_CAN.goal_distance(state) == pytest.approx(0.05 + 0.8 * 0.05 - 0.03, abs=ABS)


def test_move_can_goal_is_can_gap_beside_the_pepsi_can() -> None:
    state = world(
        sevenup_can=pose((0.52, -0.18, 0.06), 0.033, 0.06),
        pepsi_can=pose((0.52, 0.12, 0.06), 0.03, 0.06),
    )
    assert tasks.CAN_GAP == 0.04
    np.testing.assert_allclose(
        tasks._can_goal(state), [0.52, 0.12 - (0.03 + 0.033 + 0.04), 0.06], rtol=0, atol=ABS
    )


def test_goal_distance_is_from_the_goal_object_to_a_goal_that_reads_the_world() -> None:
    task = dataclasses.replace(tasks.PLACE_MUG, goal=lambda state: state.objects["bowl"].pos.copy())
    state = world(mug=pose((0.3, 0.4, 0.0), 0.04, 0.05), bowl=pose((0.6, 0.8, 0.0), 0.08, 0.03))
    assert task.goal_distance(state) == pytest.approx(0.5, abs=ABS)


def test_force_term_measures_the_distance_to_a_non_zero_expected_force() -> None:
    task = dataclasses.replace(
        tasks.PLACE_MUG, goal=lambda state: state.objects["mug"].pos.copy(), expected_force=3.0
    )

    def at(force: float) -> bool:
        return task.is_success(
            world(mug=pose((0.5, 0.0, 0.05), 0.04, 0.05), forces={"mug": (force / 2, force / 2)}), 100
        )

    assert [at(f) for f in (1.0, 1.5, 3.0, 4.5, 5.0)] == [False, True, True, True, False]


def test_task_names_and_lookup() -> None:
    assert tasks.task_names() == [
        "place_mug_in_bowl",
        "stack_bowls",
        "push_bowl_to_glass",
        "knock_over_can",
        "move_can_next_to_can",
    ]
    assert tasks.get_task("stack_bowls") is tasks.STACK_BOWLS
    with pytest.raises(tasks.TaskError, match=r"^unknown task 'x'; expected one of \['place_mug_in_bowl'"):
        tasks.get_task("x")
