import numpy as np
import pytest

from expres.services.policy.action_tokenizer import ActionTokenizer
from expres.services.policy.normalization import ActionNormalizer, StateNormalizer


def test_bin_edges_and_centres_are_uniform_over_minus_one_one():
    tok = ActionTokenizer(256)
    assert tok.edges[0] == -1.0 and tok.edges[-1] == 1.0 and len(tok.edges) == 257
    assert np.allclose(np.diff(tok.edges), 2 / 256)
    assert tok.centers[0] == pytest.approx(-1 + 1 / 256)
    assert tok.encode(np.array([-1.0, -1 + 2 / 256 - 1e-9, -1 + 2 / 256, 0.0, 1.0])).tolist() == [
        0,
        0,
        1,
        128,
        255,
    ]
    assert tok.encode(np.array([-5.0, 5.0])).tolist() == [0, 255]  # out of range clips


def test_tokenizer_round_trip_within_half_a_bin():
    tok = ActionTokenizer(256)
    values = np.linspace(-1, 1, 10001)
    decoded = tok.decode(tok.encode(values))
    assert np.max(np.abs(decoded - values)) <= tok.bin_width / 2 + 1e-6
    assert np.array_equal(tok.encode(tok.centers), np.arange(256))


def test_decode_rejects_out_of_range_ids():
    with pytest.raises(ValueError, match="bin ids"):
        ActionTokenizer(16).decode(np.array([16]))


def make_actions(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    actions = rng.normal(0.0, 0.02, size=(n, 7)).astype(np.float32)
    actions[:, 6] = np.where(rng.random(n) > 0.3, 1.0, -1.0)
    return actions


def test_normalizer_uses_1st_and_99th_percentiles_and_binary_gripper():
    actions = make_actions()
    norm = ActionNormalizer.fit(actions, gripper_index=6)
    assert np.allclose(norm.low, np.percentile(actions, 1, axis=0), atol=1e-6)
    assert np.allclose(norm.high, np.percentile(actions, 99, axis=0), atol=1e-6)
    normalized = norm.normalize(actions)
    assert normalized.min() >= -1 and normalized.max() <= 1
    assert set(np.unique(normalized[:, 6])) == {-1.0, 1.0}
    assert np.mean(np.abs(normalized[:, :6]) >= 1.0) == pytest.approx(0.02, abs=0.005)  # clipped tails


def test_normalization_round_trip_inside_the_percentile_range():
    actions = make_actions()
    norm = ActionNormalizer.fit(actions, gripper_index=6)
    inside = np.all((actions[:, :6] >= norm.low[:6]) & (actions[:, :6] <= norm.high[:6]), axis=1)
    back = norm.denormalize(norm.normalize(actions[inside]))
    assert np.allclose(back, actions[inside], atol=1e-6)


def test_denormalize_snaps_gripper_and_keeps_constant_dimensions():
    actions = make_actions()
    actions[:, 3] = 0.25  # never varies
    norm = ActionNormalizer.fit(actions, gripper_index=6)
    out = norm.denormalize(np.array([[0, 0, 0, 0.7, 0, 0, 0.2], [0, 0, 0, -0.7, 0, 0, -0.01]]))
    assert out[:, 6].tolist() == [1.0, -1.0]
    assert np.allclose(out[:, 3], 0.25, atol=1e-5)


def test_normalizer_dimension_errors_are_clear():
    norm = ActionNormalizer.fit(make_actions(), gripper_index=6)
    with pytest.raises(ValueError, match="last dimension 7"):
        norm.normalize(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="zero actions"):
        ActionNormalizer.fit(np.zeros((0, 7)), 6)


def test_state_normalizer_round_trip_and_serialisation():
    rng = np.random.default_rng(1)
    states = rng.normal(3.0, 2.0, size=(500, 4)).astype(np.float32)
    norm = StateNormalizer.fit(states)
    z = norm.normalize(states)
    assert np.allclose(z.mean(0), 0, atol=1e-4) and np.allclose(z.std(0), 1, atol=1e-3)
    again = StateNormalizer.from_dict(norm.to_dict(), 4)
    assert np.allclose(again.normalize(states), z)
