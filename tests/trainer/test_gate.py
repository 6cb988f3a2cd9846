"""The forgetting gate on a tiny policy's scores: a noise-calibrated margin, harmful adapters refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from expres.services.policy.adaptation import AdaptationConfig, adapt
from expres.services.policy.records import TrainingBatch, TrainingRecord
from expres.services.trainer import gate
from tests.support.policy import write_lora_adapter


def _record(policy, rng, chunk_scale: float = 0.05) -> TrainingRecord:
    embedding = rng.normal(size=policy.embed_dim)
    chunk = rng.uniform(-chunk_scale, chunk_scale, size=(policy.chunk_size, 7)).astype(np.float32)
    chunk[:, 6] = 1.0
    return TrainingRecord(
        (embedding / np.linalg.norm(embedding)).astype(np.float32),
        "stack the red cube",
        chunk,
        True,
        state=rng.normal(size=policy.state_dim).astype(np.float32),
    )


def test_margin_grows_with_the_noise_between_episodes(policy, tmp_path) -> None:
    rng = np.random.default_rng(0)
    held = [_record(policy, rng) for _ in range(12)]
    wild = write_lora_adapter(policy, tmp_path / "wild", scale=3.0)
    # One episode per record: the rise is judged against z standard errors of 12 differences.
    spread = gate.evaluate(policy, wild, None, None, held, [], epsilon=0.0, z=2.0)
    scores = spread["sets"]["held_out"]
    assert scores["episodes"] == 12 and scores["noise_se"] > 0
    assert scores["margin"] == pytest.approx(2.0 * scores["noise_se"])
    assert spread["passed"] == (scores["regression"] <= scores["margin"])
    # All records in one episode: no spread to calibrate on, so epsilon alone decides.
    one = gate.evaluate(policy, wild, None, None, held, [], 0.0, {"held_out": ["e"] * 12})
    assert one["sets"]["held_out"]["noise_se"] == 0.0 and one["sets"]["held_out"]["margin"] == 0.0
    with pytest.raises(ValueError, match="names 3 records"):
        gate.evaluate(policy, wild, None, None, held, [], 0.0, {"held_out": ["a", "b", "c"]})


def _site_episode(policy, rng, sign: float = 1.0, steps: int = 4) -> list[TrainingRecord]:
    """One episode of a site whose expert always moves the same way with the gripper closed (sign -1:
    every dimension the opposite), embeddings clustered per episode."""
    centre = rng.normal(size=policy.embed_dim)
    out = []
    for _ in range(steps):
        embedding = centre + 0.1 * rng.normal(size=policy.embed_dim)
        chunk = np.zeros((policy.chunk_size, 7), np.float32)
        chunk[:, :6] = sign * 0.04 + rng.normal(scale=0.002, size=(policy.chunk_size, 6))
        chunk[:, 6] = sign
        out.append(
            TrainingRecord(
                (embedding / np.linalg.norm(embedding)).astype(np.float32),
                "stack the red cube",
                chunk,
                True,
                state=rng.normal(size=policy.state_dim).astype(np.float32),
            )
        )
    return out


def test_gate_refuses_an_adapter_trained_on_wrong_actions_and_passes_a_good_one(policy, tmp_path) -> None:
    """A deliberately harmful adapter (the site's actions replaced by their opposite, gripper included)
    raises L_BC on held-out episodes of the site far beyond the noise; one trained on the right actions
    lowers it and passes."""
    rng = np.random.default_rng(3)
    train = [r for _ in range(6) for r in _site_episode(policy, rng)]
    flipped = [r for _ in range(6) for r in _site_episode(policy, rng, sign=-1.0)]
    held_episodes = [_site_episode(policy, rng) for _ in range(4)]
    held = [r for episode in held_episodes for r in episode]
    ids = {"held_out": [f"e{i}" for i, episode in enumerate(held_episodes) for _ in episode]}
    config = AdaptationConfig(
        steps=300, learning_rate=2e-2, grad_accumulation=4, lora_rank=4, bf16_autocast=False, seed=1
    )
    good = adapt(policy, [TrainingBatch(anchor=r) for r in train], config, output_dir=tmp_path / "good")
    harmful = adapt(policy, [TrainingBatch(anchor=r) for r in flipped], config, output_dir=tmp_path / "bad")
    refused = gate.evaluate(policy, harmful.adapter_dir, None, None, held, [], 0.05, ids)
    scores = refused["sets"]["held_out"]
    assert not refused["passed"] and scores["regression"] > scores["margin"] > 0
    assert "the current adapter stays" in refused["reason"]
    passed = gate.evaluate(policy, good.adapter_dir, None, None, held, [], 0.05, ids)
    assert passed["passed"] and passed["sets"]["held_out"]["regression"] < 0
    # With the good adapter serving, the harmful one is refused on the earlier set (forgetting) too.
    earlier = {"earlier": ids["held_out"]}
    against = gate.evaluate(policy, harmful.adapter_dir, good.adapter_dir, "good", [], held, 0.05, earlier)
    assert not against["passed"] and against["current_adapter_id"] == "good"


def test_both_held_out_sets_must_pass_whichever_comes_last(policy, monkeypatch) -> None:
    """The new-cycle set and the earlier set each judge the candidate: one failing set refuses it, be it
    the first or the last one scored."""
    rng = np.random.default_rng(5)
    forgotten, kept = [_record(policy, rng) for _ in range(4)], [_record(policy, rng) for _ in range(4)]
    candidate = Path("candidate")
    # L_BC per record: the candidate is 0.5 nats worse than the serving adapter on `forgotten`, as good on
    # `kept`; every record differs alike, so there is no spread and epsilon alone is the margin.
    rise = {id(r): 0.5 for r in forgotten} | {id(r): 0.0 for r in kept}

    def scores(_policy, records, adapter_dir):
        return np.array([1.0 + (rise[id(r)] if adapter_dir == candidate else 0.0) for r in records])

    monkeypatch.setattr(gate, "score_bc_per_record", scores)
    for held_out, earlier in ((forgotten, kept), (kept, forgotten)):
        verdict = gate.evaluate(policy, candidate, Path("serving"), "serving", held_out, earlier, 0.05)
        judged = {name: scores["passed"] for name, scores in verdict["sets"].items()}
        assert judged == {"held_out": held_out is kept, "earlier": earlier is kept}
        assert not verdict["passed"] and "the current adapter stays" in verdict["reason"]
    assert gate.evaluate(policy, candidate, Path("serving"), "serving", kept, kept, 0.05)["passed"]
