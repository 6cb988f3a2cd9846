"""The forgetting gate (paper eq. 4: F(T) <= epsilon): the new adapter against the serving one.

Both are scored by mean L_BC on successes the new adapter never trained on: episodes of this cycle held
out of training, and successes of earlier cycles (earlier tasks and domains). The new adapter passes
when on neither set its loss exceeds the current one's by more than epsilon; a set that is empty is
not judged. With nothing held out at all the gate cannot judge, and passes saying so.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.policy.adaptation import score_bc
from services.policy.embedded import EmbeddedPolicy
from services.policy.records import TrainingRecord


def evaluate(
    policy: EmbeddedPolicy,
    candidate_dir: Path,
    current_dir: Path | None,
    current_id: str | None,
    held_out: list[TrainingRecord],
    earlier: list[TrainingRecord],
    epsilon: float,
) -> dict[str, Any]:
    sets: dict[str, Any] = {}
    passed = True
    for name, records in (("held_out", held_out), ("earlier", earlier)):
        if not records:
            continue
        candidate = score_bc(policy, records, candidate_dir)
        current = score_bc(policy, records, current_dir)
        base = current if current_dir is None else score_bc(policy, records, None)
        regression = candidate - current
        sets[name] = {
            "records": len(records),
            "candidate_bc": candidate,
            "current_bc": current,
            "base_bc": base,
            "regression": regression,
            "passed": regression <= epsilon,
        }
        passed = passed and regression <= epsilon
    if not sets:
        reason = "no held-out or earlier successes to measure forgetting on: not judged, passed"
    elif passed:
        reason = f"mean L_BC rose by at most epsilon = {epsilon:g} on every held-out set"
    else:
        worst = max(sets, key=lambda name: sets[name]["regression"])
        reason = (
            f"mean L_BC on {worst} rose by {sets[worst]['regression']:.4f} > epsilon = {epsilon:g}: "
            "the current adapter stays"
        )
    return {
        "passed": passed,
        "epsilon": epsilon,
        "current_adapter_id": current_id,
        "sets": sets,
        "reason": reason,
    }
