"""`expres bench canary`: the operating characteristics of the canary rule, by simulation of the exact
rule (Beta(1, 1) posteriors, a look after every outcome), for candidates worse, equal and better than an
incumbent: how often each is promoted, rolled back or left undecided, and the episodes per arm it took."""

from __future__ import annotations

from typing import Any

from expres.schemas.jobs import CanaryRule
from expres.services.memory.canary import operating_characteristics

DIFFERENCES = (-0.17, -0.07, 0.0, 0.08, 0.15, 0.25)


def run_canary_benchmark(rule: CanaryRule, incumbent: float, runs: int, seed: int) -> dict[str, Any]:
    rows = []
    for index, difference in enumerate(DIFFERENCES):
        c = operating_characteristics(rule, incumbent + difference, incumbent, runs, seed=seed + index)
        rows.append(
            {
                "difference": difference,
                "candidate_rate": round(c.candidate_rate, 4),
                "promoted": c.promoted,
                "rolled_back": c.rolled_back,
                "kept_incumbent": c.kept,
                "episodes_per_arm": round(c.mean_episodes_per_arm, 1),
            }
        )
    return {"rule": rule.model_dump(), "incumbent_rate": incumbent, "runs": runs, "rows": rows}


def format_canary_benchmark(result: dict[str, Any]) -> str:
    rule = result["rule"]
    lines = [
        f"canary rule: promote at P >= {rule['promote_at']}, roll back at P <= {rule['rollback_at']}, "
        f"{rule['min_episodes']}-{rule['max_episodes']} episodes per arm, at the cap the {rule.get('at_cap', 'incumbent')}; incumbent "
        f"{result['incumbent_rate']:.2f}; {result['runs']} simulated canaries per row",
        f"{'candidate - incumbent':>22} {'promoted':>9} {'rolled back':>12} {'kept':>6} {'episodes/arm':>13}",
    ]
    for row in result["rows"]:
        lines.append(
            f"{row['difference']:>+22.2f} {row['promoted']:>9.1%} {row['rolled_back']:>12.1%} "
            f"{row['kept_incumbent']:>6.1%} {row['episodes_per_arm']:>13.1f}"
        )
    return "\n".join(lines)
