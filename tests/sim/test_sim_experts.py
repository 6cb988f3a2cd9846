import numpy as np
import pytest

from expres.clients.sim import expert_takeover, run_expert_episode, task_names
from expres.clients.sim.rollout import make_env, run_episode

TASKS = ["place_mug_in_bowl", "stack_bowls", "push_bowl_to_glass", "knock_over_can", "move_can_next_to_can"]


def test_the_five_tasks_are_registered():
    assert task_names() == TASKS


@pytest.mark.parametrize("domain", ["source", "target"])
@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_well_inside_t_max(task, domain):
    env = make_env(task=task, domain=domain, image_size=32)
    for seed in (0, 1):
        episode = run_episode(env, seed, record=False)
        assert episode.success, f"{task} in {domain}, seed {seed}"
        assert episode.steps <= 60
    env.close()


@pytest.mark.parametrize("domain", ["ood_objects", "ood_size", "ood_background"])
def test_expert_handles_structural_ood_domains(domain):
    task = {
        "ood_objects": "stack_bowls",
        "ood_size": "knock_over_can",
        "ood_background": "place_mug_in_bowl",
    }[domain]
    env = make_env(task=task, domain=domain, image_size=32)
    assert run_episode(env, 0, record=False).success
    env.close()


def test_run_expert_episode_returns_aligned_arrays_with_clean_labels():
    episode = run_expert_episode("move_can_next_to_can", "source", seed=2, image_size=40, noise=0.2)
    steps = len(episode["actions"])
    assert episode["images"].shape == (steps, 40, 40, 3) and episode["images"].dtype == np.uint8
    assert episode["states"].shape[0] == steps and episode["object_positions"].shape == (steps, 2, 3)
    assert episode["actions"].dtype == np.float32 and episode["actions"].shape == (steps, 7)
    assert episode["instruction"] == "move the 7up can next to the pepsi can"
    assert isinstance(episode["success"], bool)


def test_noise_perturbs_the_motion_but_not_the_labels():
    env = make_env(task="knock_over_can", image_size=32)
    clean = run_episode(env, 4)
    noisy = run_episode(env, 4, noise=0.3)
    assert not np.allclose(np.stack(noisy.executed)[: len(noisy.actions)], np.stack(noisy.actions))
    np.testing.assert_array_equal(clean.actions[0], noisy.actions[0])
    env.close()


def test_expert_label_is_valid_when_another_policy_drove():
    """DAgger: after random steps the expert, taking over from wherever the arm is, still succeeds."""
    env = make_env(task="place_mug_in_bowl", image_size=32)
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=5)
    for _ in range(8):
        obs, _, _, _, info = env.step(
            rng.uniform(-1, 1, 7).astype(np.float32) * np.array([0.05] * 3 + [0.1] * 3 + [1])
        )
    for _ in range(80):
        obs, _, terminated, truncated, info = env.step(info["expert_action"])
        if terminated or truncated:
            break
    assert info["success"]
    env.close()


def test_an_operator_takeover_records_the_expert_from_where_the_robot_stopped():
    """The corrective demonstration starts at the state the other driver left: its first frame is
    that state's, its steps are counted from there, and the env's step budget still applies."""
    env = make_env(task="stack_bowls", image_size=32)
    rng = np.random.default_rng(1)
    obs, info = env.reset(seed=3)
    for _ in range(30):
        obs, _, terminated, _, info = env.step(
            rng.uniform(-1, 1, 7).astype(np.float32) * np.array([0.05] * 3 + [0.1] * 3 + [1])
        )
        assert not terminated
    again, again_info = env.observe()  # no step taken
    np.testing.assert_array_equal(again["image"], obs["image"])
    assert again_info["step"] == info["step"] == 30
    demo = expert_takeover(env)
    assert demo["success"] and env.world.step == 30 + len(demo["actions"]) < env.t_max
    np.testing.assert_array_equal(demo["images"][0], obs["image"])
    np.testing.assert_array_equal(demo["states"][0], obs["state"])
    np.testing.assert_array_equal(demo["actions"][0], info["expert_action"])
    assert len(demo["images"]) == len(demo["states"]) == len(demo["actions"])
    # with too few steps left the operator cannot finish: a failed takeover, truncated at t_max
    obs, info = env.reset(seed=3)
    for _ in range(env.t_max - 2):
        obs, _, _, _, info = env.step(np.zeros(7, np.float32))
    short = expert_takeover(env)
    assert not short["success"] and len(short["actions"]) == 2
    env.close()


def test_success_needs_the_object_released():
    """At the goal but still gripped is not success: |gripper force - 0 N| must be under 2 N."""
    env = make_env(task="place_mug_in_bowl", image_size=32)
    obs, info = env.reset(seed=0)
    held_at_goal = False
    for _ in range(60):
        obs, _, terminated, _, info = env.step(info["expert_action"])
        if info["goal_distance"] < 0.05 and info["grip_force"] > 2.0:
            held_at_goal = True
            assert not info["success"]
        if terminated:
            break
    assert held_at_goal and info["success"] and info["grip_force"] < 2.0
    env.close()


@pytest.mark.parametrize("domain", ["source", "ood_size"])
def test_a_standing_can_is_not_knocked_over(domain):
    env = make_env(task="knock_over_can", domain=domain, image_size=32)
    _, info = env.reset(seed=0)
    assert not info["success"] and info["goal_distance"] > 0.05
    _, _, terminated, _, info = env.step(np.zeros(7, dtype=np.float32))
    assert not terminated
    env.close()


@pytest.mark.parametrize("domain", ["source", "target", "ood_objects", "ood_size"])
def test_no_task_starts_solved(domain):
    for task in TASKS:
        env = make_env(task=task, domain=domain, image_size=16)
        for seed in range(3):
            _, info = env.reset(seed=seed)
            assert info["goal_distance"] > 0.06 and not info["success"], (task, domain, seed)
        env.close()
