import dataclasses
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from expres.clients.sim import ACTION_HIGH, ACTION_LOW, STATE_LAYOUT, load_domain, make_env
from expres.clients.sim.env import ENV_ID, STATE_DIM
from expres.clients.sim.tasks import TASKS, TaskError
from expres.clients.sim.world import WorldState


@pytest.fixture(scope="module")
def env():
    environment = make_env(task="place_mug_in_bowl", domain="source", image_size=64)
    yield environment
    environment.close()


def test_check_env_passes():
    environment = gym.make(ENV_ID, task="knock_over_can", domain="source", image_size=48)
    check_env(environment.unwrapped, skip_render_check=False)
    environment.close()


def test_gymnasium_makes_the_env_with_no_import_of_ours():
    """Gymnasium 1.x loads no plugin entry points; the module-qualified id imports what registers it."""
    import subprocess
    import sys

    code = (
        "import gymnasium as gym\n"
        "env = gym.make('expres.clients.sim.env:expres/FrankaTabletop-v0', task='knock_over_can', image_size=32)\n"
        "obs, info = env.reset(seed=0)\n"
        "print(obs['image'].shape, info['task'])\n"
    )
    answer = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert answer.returncode == 0, answer.stderr
    assert answer.stdout.strip() == "(32, 32, 3) knock_over_can"


def test_observation_and_info_follow_the_contract(env):
    obs, info = env.reset(seed=3)
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (STATE_DIM,) and obs["state"].dtype == np.float32
    assert {"task", "domain", "instruction", "success", "step", "object_positions", "expert_action"} <= set(
        info
    )
    assert info["instruction"] == "place the white mug in the bowl"
    assert info["object_positions"].shape == (2, 3) and info["object_positions"].dtype == np.float32
    assert info["expert_action"].shape == (7,) and info["expert_action"].dtype == np.float32
    assert np.all(info["expert_action"] <= ACTION_HIGH) and np.all(info["expert_action"] >= ACTION_LOW)
    # The gripper starts open, pointing down (identity TCP orientation), above the table.
    state = obs["state"]
    assert state[STATE_LAYOUT["gripper"]][0] == pytest.approx(1.0, abs=0.05)
    np.testing.assert_allclose(state[STATE_LAYOUT["ee_quat"]], [1, 0, 0, 0], atol=0.02)
    assert 0.2 < state[STATE_LAYOUT["ee_pos"]][2] < 0.4
    # Objects rest on the table (z = 0 in the base frame) inside the workspace.
    assert np.all(info["object_positions"][:, 2] > 0) and np.all(info["object_positions"][:, 0] > 0.3)


def test_same_seed_and_actions_give_the_same_trajectory_and_images(env):
    actions = np.random.default_rng(0).uniform(ACTION_LOW, ACTION_HIGH, size=(6, 7)).astype(np.float32)

    def roll():
        obs, _ = env.reset(seed=11)
        states, images = [obs["state"]], [obs["image"]]
        for action in actions:
            obs, *_ = env.step(action)
            states.append(obs["state"])
            images.append(obs["image"])
        return np.stack(states), np.stack(images)

    first, second = roll(), roll()
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])
    other, _ = env.reset(seed=12)
    assert not np.array_equal(other["state"], first[0][0]) or not np.array_equal(other["image"], first[1][0])


def test_a_position_command_moves_the_tcp_that_way(env):
    obs, _ = env.reset(seed=0)
    start = obs["state"][STATE_LAYOUT["ee_pos"]].copy()
    for _ in range(3):
        obs, *_ = env.step(np.array([0.03, -0.02, -0.02, 0, 0, 0, -1], dtype=np.float32))
    moved = obs["state"][STATE_LAYOUT["ee_pos"]] - start
    commanded = np.array([0.09, -0.06, -0.06])
    assert moved @ commanded / (commanded @ commanded) > 0.75
    assert np.linalg.norm(moved - commanded) < 0.03


def test_a_rotation_command_turns_the_gripper(env):
    env.reset(seed=0)
    for _ in range(2):
        obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 0.2, -1], dtype=np.float32))
    assert obs["state"][STATE_LAYOUT["ee_rpy"]][2] > 0.25


def test_gripper_command_closes_the_fingers(env):
    env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 0, 1], dtype=np.float32))
    assert obs["state"][STATE_LAYOUT["gripper"]][0] < 0.1


def test_bad_actions_raise_clear_errors(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"non-finite values in \['dy'\]"):
        env.step(np.array([0, np.nan, 0, 0, 0, 0, 0], dtype=np.float32))
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        env.step(np.zeros(6, dtype=np.float32))


def test_out_of_bound_actions_are_clipped_not_rejected(env):
    env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(np.full(7, 50.0, dtype=np.float32))
    assert np.all(np.isfinite(obs["state"])) and info["step"] == 1


def test_truncated_at_t_max():
    environment = make_env(task="knock_over_can", image_size=32, t_max=3)
    environment.reset(seed=0)
    flags = [environment.step(np.zeros(7, dtype=np.float32))[3] for _ in range(3)]
    assert flags == [False, False, True]
    environment.close()


@pytest.mark.parametrize("name", sorted(TASKS))
def test_success_rule_is_within_5_cm_within_2_n_and_before_t_max(name):
    """The paper's success detector at its edges, for every task: goal distance < 5 cm, |grip force -
    expected| < 2 N, step < t_max (each strict)."""
    task = dataclasses.replace(TASKS[name], goal=lambda world: np.zeros(3), goal_point=None)

    def world(distance: float = 0.0, extra_force: float = 0.0, step: int = 10) -> WorldState:
        force = task.expected_force + extra_force
        return WorldState(
            step=step,
            ee_pos=np.zeros(3),
            ee_mat=np.eye(3),
            gripper_width=0.08,
            objects={task.goal_role: SimpleNamespace(pos=np.array([distance, 0.0, 0.0]))},
            finger_forces={task.goal_role: (force / 2, force / 2)},
        )

    assert task.is_success(world(), t_max=100)
    assert [task.is_success(world(distance=d), 100) for d in (0.049, 0.05, 0.051)] == [True, False, False]
    assert [task.is_success(world(extra_force=f), 100) for f in (1.9, 2.0, 2.1)] == [True, False, False]
    assert [task.is_success(world(step=s), 100) for s in (99, 100, 101)] == [True, False, False]


def test_unknown_task_lists_the_valid_ones():
    with pytest.raises(TaskError, match=r"unknown task 'juggle'; expected one of \[.*'stack_bowls'.*\]"):
        make_env(task="juggle")


def test_bad_constructor_arguments_name_the_field():
    with pytest.raises(ValueError, match="image_size"):
        make_env(image_size=0)
    with pytest.raises(ValueError, match="render_quality"):
        make_env(render_quality="ultra")


def test_wrist_camera_adds_an_image():
    environment = make_env(task="knock_over_can", image_size=32, wrist_camera=True)
    obs, _ = environment.reset(seed=0)
    assert obs["wrist_image"].shape == (32, 32, 3)
    assert not np.array_equal(obs["wrist_image"], obs["image"])
    environment.close()


def test_domain_switch_at_reset_recompiles_only_when_structure_differs():
    environment = make_env(task="stack_bowls", domain="source", image_size=48)
    first, _ = environment.reset(seed=0)
    model = environment.model
    target = load_domain("target")
    relit = load_domain("source").model_copy(
        update={"name": "relit", "lighting": target.lighting, "camera": target.camera}
    )
    shifted, info = environment.reset(seed=0, options={"domain": relit})
    assert environment.model is model, "lights/colours/camera must not recompile"
    assert info["domain"] == "relit"
    assert np.abs(first["image"].astype(int) - shifted["image"].astype(int)).mean() > 5
    environment.reset(seed=0, options={"domain": "ood_objects"})
    assert environment.model is not model, "a new bowl geometry needs a new model"
    with pytest.raises(ValueError, match="unknown reset options"):
        environment.reset(options={"speed": 2})
    environment.close()


def test_full_quality_renders_a_different_image():
    fast = make_env(task="knock_over_can", image_size=64, render_quality="fast")
    full = make_env(task="knock_over_can", image_size=64, render_quality="full")
    a, _ = fast.reset(seed=0)
    b, _ = full.reset(seed=0)
    np.testing.assert_array_equal(a["state"], b["state"])
    assert not np.array_equal(a["image"], b["image"])
    fast.close()
    full.close()
