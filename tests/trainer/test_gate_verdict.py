"""The forgetting gate's verdict on hand-set L_BC values: regression, noise, margin, reason, fields."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from expres.services.trainer import gate

POLICY = object()


CANDIDATE, SERVING = Path("candidate"), Path("serving")


def record(candidate: float, serving: float = 1.0, base: float = 3.0, success: bool = True) -> Any:
    """A record whose L_BC is `candidate` under the new adapter, `serving` under the serving one and
    `base` under the base trunk."""
    return SimpleNamespace(success=success, scores={CANDIDATE: candidate, SERVING: serving, None: base})


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[tuple[Path | None, int]]:
    seen: list[tuple[Path | None, int]] = []

    def scores(policy: Any, records: list[Any], adapter_dir: Path | None) -> np.ndarray:
        assert policy is POLICY
        assert records and all(r.success for r in records)  # only the set's successes are scored
        seen.append((adapter_dir, len(records)))
        return np.array([r.scores[adapter_dir] for r in records])

    monkeypatch.setattr(gate, "score_bc_per_record", scores)
    return seen


def test_a_set_is_scored_per_episode_and_every_field_is_exact(calls) -> None:
    held_out = [
        record(1.0, 1.0, 2.0),
        record(1.2, 0.8, 2.5),
        record(9.0, 9.0, 9.0, success=False),  # failures are never scored
        record(1.5, 1.1, 3.0),
        record(2.0, 1.0, 3.5),
    ]
    episodes = {"held_out": ["a", "a", "b", "c"], "earlier": ["unused"]}
    verdict = gate.evaluate(POLICY, CANDIDATE, SERVING, "serving-7", held_out, [], 0.05, episodes, z=2.0)
    differences = {"a": [0.0, 0.4], "b": [0.4], "c": [1.0]}
    means = [float(np.mean(v)) for v in differences.values()]  # 0.2, 0.4, 1.0
    noise = float(np.std(means, ddof=1) / math.sqrt(3))
    assert noise == pytest.approx(0.2403701, rel=1e-6)
    scores = verdict["sets"]["held_out"]
    assert scores == {
        "records": 4,
        "episodes": 3,
        "candidate_bc": pytest.approx(1.425),
        "current_bc": pytest.approx(0.975),
        "base_bc": pytest.approx(2.75),
        "regression": pytest.approx(0.45),
        "noise_se": pytest.approx(noise, rel=1e-9),
        "margin": pytest.approx(2.0 * noise, rel=1e-9),
        "passed": True,  # 0.45 <= 0.48
    }
    assert verdict == {
        "passed": True,
        "epsilon": 0.05,
        "z": 2.0,
        "current_adapter_id": "serving-7",
        "sets": {"held_out": scores},
        "reason": "mean L_BC rose by at most its margin (epsilon = 0.05, z = 2) on every held-out set",
    }
    # Candidate, serving and base adapters each scored once, on the four successes.
    assert calls == [(CANDIDATE, 4), (SERVING, 4), (None, 4)]


def test_two_episodes_already_give_a_standard_error_and_z_scales_it(calls) -> None:
    earlier = [record(2.45), record(1.55)]  # differences 1.45 and 0.55: se = 0.9 / 2 = 0.45
    verdict = gate.evaluate(POLICY, CANDIDATE, SERVING, "s", [], earlier, 0.05, z=3.0)
    scores = verdict["sets"]["earlier"]
    assert list(verdict["sets"]) == ["earlier"]
    assert scores["episodes"] == 2 and scores["noise_se"] == pytest.approx(0.45)
    assert scores["margin"] == pytest.approx(1.35) and scores["regression"] == pytest.approx(1.0)
    assert verdict["passed"] is True and "(epsilon = 0.05, z = 3)" in verdict["reason"]


def test_without_a_serving_adapter_the_base_is_the_current_and_is_scored_once(calls) -> None:
    held_out = [record(1.5, base=1.0), record(1.5, base=2.0)]
    verdict = gate.evaluate(POLICY, CANDIDATE, None, None, held_out, [], 0.6)
    scores = verdict["sets"]["held_out"]
    assert scores["current_bc"] == scores["base_bc"] == pytest.approx(1.5)
    assert scores["regression"] == pytest.approx(0.0) and verdict["current_adapter_id"] is None
    assert calls == [(CANDIDATE, 2), (None, 2)]


def test_a_rise_equal_to_the_margin_passes_and_one_above_it_does_not(calls) -> None:
    # Every episode rises by exactly 0.5: no spread, the margin is epsilon alone.
    same = [record(1.5), record(1.5), record(1.5)]
    at = gate.evaluate(POLICY, CANDIDATE, SERVING, "s", same, [], 0.5)
    assert at["sets"]["held_out"]["noise_se"] == 0.0 and at["sets"]["held_out"]["margin"] == 0.5
    assert at["sets"]["held_out"]["regression"] == 0.5 and at["passed"] is True
    below = gate.evaluate(POLICY, CANDIDATE, SERVING, "s", same, [], 0.4999)
    assert below["passed"] is False and below["sets"]["held_out"]["passed"] is False


def test_one_episode_has_no_standard_error(calls) -> None:
    held_out = [record(1.2), record(3.0)]
    verdict = gate.evaluate(POLICY, CANDIDATE, SERVING, "s", held_out, [], 0.01, {"held_out": ["e", "e"]})
    scores = verdict["sets"]["held_out"]
    assert scores["episodes"] == 1 and scores["noise_se"] == 0.0 and scores["margin"] == 0.01


def test_the_reason_names_the_set_furthest_beyond_its_margin(calls) -> None:
    # held_out: rise 1.0 against a margin of 0.9 (two episodes, z = 2: margin = |1.45 - 0.55|);
    # earlier: rise 0.8 against epsilon 0.05 (one episode). Furthest beyond: earlier, by 0.75.
    held_out = [record(2.45), record(1.55)]
    earlier = [record(1.8), record(1.8)]
    episodes = {"earlier": ["x", "x"]}
    verdict = gate.evaluate(POLICY, CANDIDATE, SERVING, "s", held_out, earlier, 0.05, episodes, z=2.0)
    assert verdict["sets"]["held_out"]["margin"] == pytest.approx(0.9)
    assert [verdict["sets"][name]["passed"] for name in ("held_out", "earlier")] == [False, False]
    assert verdict["passed"] is False
    assert verdict["reason"] == (
        "mean L_BC on earlier rose by 0.8000 > margin 0.0500 (epsilon = 0.05, z = 2): "
        "the current adapter stays"
    )


def test_a_set_without_successes_is_skipped_and_the_next_one_still_judged(calls) -> None:
    failures = [record(9.0, success=False)]
    verdict = gate.evaluate(POLICY, CANDIDATE, SERVING, "s", failures, [record(1.0)], 0.05)
    assert list(verdict["sets"]) == ["earlier"] and verdict["passed"] is True
    nothing = gate.evaluate(POLICY, CANDIDATE, SERVING, "s", failures, failures, 0.05)
    assert nothing == {
        "passed": True,
        "epsilon": 0.05,
        "z": gate.DEFAULT_Z,
        "current_adapter_id": "s",
        "sets": {},
        "reason": "no held-out or earlier successes to measure forgetting on: not judged, passed",
    }
    assert gate.DEFAULT_Z == 2.0


@pytest.mark.parametrize(("name", "ids"), [("held_out", ["a", "b", "c"]), ("earlier", ["a"] * 5)])
def test_episode_ids_must_name_every_success_of_their_set(calls, name: str, ids: list[str]) -> None:
    successes = [record(1.0) for _ in range(4)]
    with pytest.raises(
        ValueError, match=rf"^episodes\['{name}'\] names {len(ids)} records, the set holds 4$"
    ):
        gate.evaluate(POLICY, CANDIDATE, SERVING, "s", successes, successes, 0.05, {name: ids})


def test_episode_standard_error_pairs_every_difference_with_its_episode() -> None:
    assert gate._episode_standard_error(np.array([0.0, 1.0]), ["a", "b"]) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        gate._episode_standard_error(np.array([0.0, 1.0, 2.0]), ["a", "b"])
