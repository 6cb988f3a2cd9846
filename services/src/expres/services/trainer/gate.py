"""The forgetting gate (paper eq. 4: F(T) <= epsilon): the new adapter against the serving one.

Both are scored by L_BC on successes the new adapter never trained on: episodes of this cycle held out
of training (the current site), and episodes of earlier cycles held out of replay (earlier tasks and
sites). On each set the regression is the rise of the mean L_BC from the serving adapter to the new
one. Episodes differ far more than records of one episode do, so the noise of that rise is the standard
error of the per-episode differences; the new adapter passes a set when the rise is within
max(epsilon, z * that standard error), i.e. when it is neither above the tolerated epsilon nor beyond
what the choice of held-out episodes explains. A set that is empty is not judged; with nothing held out
at all the gate cannot judge, and passes saying so.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from expres.services.policy.adaptation import score_bc_per_record
from expres.services.policy.protocol import AdaptablePolicy
from expres.services.policy.records import TrainingRecord

DEFAULT_Z = 2.0


def evaluate(
    policy: AdaptablePolicy,
    candidate_dir: Path,
    current_dir: Path | None,
    current_id: str | None,
    held_out: list[TrainingRecord],
    earlier: list[TrainingRecord],
    epsilon: float,
    episodes: Mapping[str, Sequence[str]] | None = None,
    z: float = DEFAULT_Z,
) -> dict[str, Any]:
    """`episodes[name]`: the episode id of each success record of set `name` ("held_out", "earlier");
    without it every record counts as its own episode."""
    sets: dict[str, Any] = {}
    passed = True
    for name, records in (("held_out", held_out), ("earlier", earlier)):
        successes = [r for r in records if r.success]
        if not successes:
            continue
        candidate = score_bc_per_record(policy, successes, candidate_dir)
        current = score_bc_per_record(policy, successes, current_dir)
        base = current if current_dir is None else score_bc_per_record(policy, successes, None)
        ids = list((episodes or {}).get(name) or range(len(successes)))
        if len(ids) != len(successes):
            raise ValueError(f"episodes[{name!r}] names {len(ids)} records, the set holds {len(successes)}")
        regression = float(candidate.mean() - current.mean())
        noise = _episode_standard_error(candidate - current, ids)
        margin = max(epsilon, z * noise)
        ok = regression <= margin
        sets[name] = {
            "records": len(successes),
            "episodes": len(set(ids)),
            "candidate_bc": float(candidate.mean()),
            "current_bc": float(current.mean()),
            "base_bc": float(base.mean()),
            "regression": regression,
            "noise_se": noise,
            "margin": margin,
            "passed": ok,
        }
        passed = passed and ok
    if not sets:
        reason = "no held-out or earlier successes to measure forgetting on: not judged, passed"
    elif passed:
        reason = (
            f"mean L_BC rose by at most its margin (epsilon = {epsilon:g}, z = {z:g}) on every held-out set"
        )
    else:
        worst = max(sets, key=lambda name: sets[name]["regression"] - sets[name]["margin"])
        reason = (
            f"mean L_BC on {worst} rose by {sets[worst]['regression']:.4f} > margin "
            f"{sets[worst]['margin']:.4f} (epsilon = {epsilon:g}, z = {z:g}): the current adapter stays"
        )
    return {
        "passed": passed,
        "epsilon": epsilon,
        "z": z,
        "current_adapter_id": current_id,
        "sets": sets,
        "reason": reason,
    }


def _episode_standard_error(differences: np.ndarray, episode_ids: Sequence[Any]) -> float:
    """Standard error of the mean of per-episode mean differences (0 with fewer than two episodes)."""
    by_episode: dict[Any, list[float]] = {}
    for value, episode in zip(differences.tolist(), episode_ids, strict=True):
        by_episode.setdefault(episode, []).append(value)
    means = [float(np.mean(v)) for v in by_episode.values()]
    if len(means) < 2:
        return 0.0
    return float(np.std(means, ddof=1) / math.sqrt(len(means)))
