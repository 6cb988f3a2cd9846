"""Aggregates of a results dict: success counts, per-seed rates, mean and standard error, curves.

A results dict (what `expres experiment` writes to results.json) holds flat lists; the ones used here:
  rollouts:    {seed, model, split, task, domain, env_seed, episode, success, steps}
  adaptations: {seed, model, method, wall_time_s, triplet_fraction, gate_passed, ...}
  retrieval:   {seed, split, queries, mean_topk_similarity, random_similarity, same_task_fraction, k}
  memory:      {seed, bytes_per_experience, raw_bytes_per_experience, ...}
  online_attempts:    {seed, online, cycle, task, success, adapter_id, ...}   (the online loop)
  online_adaptations: {seed, model, cycle, fired, gate_passed, serving_adapter_id, ...}
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

Rollout = Mapping[str, Any]


@dataclass(frozen=True)
class Count:
    successes: int
    trials: int

    @property
    def rate(self) -> float | None:
        return self.successes / self.trials if self.trials else None

    def fraction(self) -> str:
        return f"{self.successes}/{self.trials}"


@dataclass(frozen=True)
class MeanSE:
    mean: float | None
    se: float | None  # None with fewer than two seeds
    n: int

    def percent(self, digits: int = 1) -> str:
        if self.mean is None:
            return "—"
        text = f"{100 * self.mean:.{digits}f}"
        return text if self.se is None else f"{text} ± {100 * self.se:.{digits}f}"

    def plain(self, digits: int = 2, unit: str = "") -> str:
        if self.mean is None:
            return "—"
        text = f"{self.mean:.{digits}f}"
        return f"{text}{unit}" if self.se is None else f"{text} ± {self.se:.{digits}f}{unit}"


def mean_se(values: Iterable[float | None]) -> MeanSE:
    """Mean and standard error of the mean (sample standard deviation / sqrt(n)), Nones dropped."""
    kept = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not kept:
        return MeanSE(None, None, 0)
    mean = float(np.mean(kept))
    se = float(np.std(kept, ddof=1) / math.sqrt(len(kept))) if len(kept) > 1 else None
    return MeanSE(mean, se, len(kept))


def select(rollouts: Iterable[Rollout], **match: Any) -> list[Rollout]:
    return [r for r in rollouts if all(r.get(name) == value for name, value in match.items())]


def count(rollouts: Iterable[Rollout]) -> Count:
    items = list(rollouts)
    return Count(sum(bool(r["success"]) for r in items), len(items))


def seeds_of(results: Mapping[str, Any]) -> list[int]:
    return sorted({int(r["seed"]) for r in results.get("rollouts", [])})


def models_of(results: Mapping[str, Any]) -> list[str]:
    """Models in the order the run declared, then any others that appear in the rollouts."""
    declared = list(results.get("models", []))
    seen = [m for m in dict.fromkeys(r["model"] for r in results.get("rollouts", [])) if m not in declared]
    return declared + seen


def tasks_of(results: Mapping[str, Any]) -> list[str]:
    declared = list(results.get("config", {}).get("tasks", []))
    seen = [t for t in dict.fromkeys(r["task"] for r in results.get("rollouts", [])) if t not in declared]
    return declared + seen


def seed_rates(rollouts: Sequence[Rollout], seeds: Sequence[int], **match: Any) -> list[float | None]:
    """The success rate of each seed over the rollouts matching `match` (None where a seed has none)."""
    return [count(select(rollouts, seed=seed, **match)).rate for seed in seeds]


def split_summary(results: Mapping[str, Any], model: str, split: str) -> MeanSE:
    rollouts = results.get("rollouts", [])
    return mean_se(seed_rates(rollouts, seeds_of(results), model=model, split=split))


def average_summary(results: Mapping[str, Any], model: str, splits: Sequence[str]) -> MeanSE:
    """Per seed, the unweighted mean of the splits' rates; then mean and SE over seeds."""
    rollouts = results.get("rollouts", [])
    per_seed: list[float | None] = []
    for seed in seeds_of(results):
        rates = [count(select(rollouts, seed=seed, model=model, split=s)).rate for s in splits]
        kept = [r for r in rates if r is not None]
        per_seed.append(float(np.mean(kept)) if kept else None)
    return mean_se(per_seed)


def curve_order(rollouts: Sequence[Rollout]) -> list[Rollout]:
    """The order a deployment would meet them: episode i of every task before episode i + 1,
    in-distribution before OOD before source."""
    split_rank = {"in_distribution": 0, "ood": 1, "source": 2}
    return sorted(rollouts, key=lambda r: (split_rank.get(r["split"], 3), r.get("episode", 0), r["task"]))


def moving_average(values: Sequence[float] | np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average; the first window-1 points average what exists so far."""
    data = np.asarray(values, dtype=float)
    if data.size == 0:
        return data
    cumulative = np.cumsum(np.insert(data, 0, 0.0))
    out = np.empty_like(data)
    for index in range(data.size):
        start = max(0, index + 1 - window)
        out[index] = (cumulative[index + 1] - cumulative[start]) / (index + 1 - start)
    return out


def learning_curve(results: Mapping[str, Any], model: str, window: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative success rate over a model's evaluation rollouts (in-distribution and OOD), smoothed
    by a moving average of `window`, as (mean over seeds, standard error over seeds); seeds with fewer
    rollouts are cut to the shortest."""
    rollouts = results.get("rollouts", [])
    curves = []
    for seed in seeds_of(results):
        ordered = curve_order(
            [r for r in select(rollouts, seed=seed, model=model) if r["split"] in ("in_distribution", "ood")]
        )
        if not ordered:
            continue
        successes = np.array([float(r["success"]) for r in ordered])
        cumulative = np.cumsum(successes) / np.arange(1, successes.size + 1)
        curves.append(moving_average(cumulative, window))
    if not curves:
        return np.zeros(0), np.zeros(0)
    length = min(c.size for c in curves)
    stacked = np.stack([c[:length] for c in curves])
    se = stacked.std(axis=0, ddof=1) / math.sqrt(len(curves)) if len(curves) > 1 else np.zeros(length)
    return stacked.mean(axis=0), se


def adaptation_summary(results: Mapping[str, Any], model: str, field: str) -> MeanSE:
    return mean_se(a.get(field) for a in results.get("adaptations", []) if a["model"] == model)


def retrieval_summary(results: Mapping[str, Any], split: str, field: str) -> MeanSE:
    return mean_se(r.get(field) for r in results.get("retrieval", []) if r["split"] == split)


def memory_summary(results: Mapping[str, Any], field: str) -> MeanSE:
    return mean_se(m.get(field) for m in results.get("memory", []))


def online_methods(results: Mapping[str, Any]) -> list[str]:
    """Methods of the online loop, in the order they ran."""
    return list(dict.fromkeys(a["online"].rsplit("/", 1)[-1] for a in results.get("online_attempts", [])))


def online_curve(
    results: Mapping[str, Any], method: str, of: str = "online_attempts"
) -> list[tuple[int, MeanSE, Count]]:
    """Per round of the online loop: success of the robot's attempts (`online_attempts`) or of the
    serving policy on the fixed evaluation layouts (`online_evaluations`), mean ± SE over seeds and summed."""
    attempts = [a for a in results.get(of, []) if a["online"].endswith(f"/{method}")]
    seeds = sorted({a["seed"] for a in attempts})
    curve = []
    for cycle in sorted({a["cycle"] for a in attempts}):
        round_ = [a for a in attempts if a["cycle"] == cycle]
        rates = [count([a for a in round_ if a["seed"] == seed]).rate for seed in seeds]
        curve.append((cycle, mean_se(rates), count(round_)))
    return curve
