"""Calibrates the simulated operator of `expres experiment --takeover-drift K` before any loop with it is
measured: the base policy runs episodes on validation attempt layouts that no run uses (attempt indices
200 and up of the `validation` plan; rounds use 0-29, canary extras 400 and up), nothing stored, and for
each episode prints its success and the longest run of steps in which the robot moved against the
expert's direction (and, separately, against its direction or its gripper): what `DriftWatch` counts.
K is then chosen above every success's longest run, so that the operator takes over failures, not
successes.

    .venv/bin/python scripts/calibrate_takeover.py --episodes 8 --json runs/takeover-calibration.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from expres.clients.runner.config import TARGET_DOMAIN, TASKS
from expres.clients.runner.rollouts import against_expert
from expres.clients.runner.seeds import SeedPlan
from expres.clients.runtime import RobotRuntime, client_act
from expres.clients.sdk import ExpresClient
from expres.clients.sim import make_env
from expres.clients.supervisor import LocalStack

FIRST_UNUSED_ATTEMPT = 200


def longest_runs(executed: np.ndarray, expert: np.ndarray) -> tuple[int, int]:
    """(moving against the expert, moving or gripping against it): the longest runs, in steps."""
    best_move = best_any = move = either = 0
    for action, label in zip(executed, expert, strict=True):
        against, gripper = against_expert(action, label)
        move = move + 1 if against else 0
        either = either + 1 if against or gripper else 0
        best_move, best_any = max(best_move, move), max(best_any, either)
    return best_move, best_any


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=8, help="episodes per task")
    parser.add_argument("--json", type=Path, default=None, help="write the rows here too")
    args = parser.parse_args()
    plan = SeedPlan(0, "validation")
    rows: list[dict[str, Any]] = []
    env_vars = {"EXPRES_TORCH_THREADS": "1", "EXPRES_STEERING": "off"}
    with tempfile.TemporaryDirectory() as root, LocalStack(Path(root), env_vars) as stack:
        stack.memory.start(wait_for="/readyz")
        inference = stack.service("inference").start(wait_for="/readyz")
        runtime = RobotRuntime(client_act(ExpresClient(inference.url)))
        for task_index, task in enumerate(TASKS):
            env = make_env(task=task, domain=TARGET_DOMAIN, image_size=224)
            for episode in range(args.episodes):
                record = runtime.run_episode(
                    env,
                    f"calibration-{task_index}-{episode}",
                    seed=plan.attempt(task_index, FIRST_UNUSED_ATTEMPT + episode),
                    store=False,
                    record_expert=True,
                )
                assert record.expert_actions is not None
                move, either = longest_runs(record.executed_actions, record.expert_actions)
                rows.append(
                    {
                        "task": task,
                        "success": record.success,
                        "steps": record.steps,
                        "move": move,
                        "any": either,
                    }
                )
                print(
                    f"{task:22s} {'success' if record.success else 'failure'} {record.steps:3d} steps, "
                    f"longest run against the expert: {move} moving, {either} moving or gripping"
                )
            env.close()
    for success in (True, False):
        mine = sorted(r["any"] for r in rows if r["success"] is success)
        if mine:
            print(f"{'successes' if success else 'failures'}: {len(mine)}, longest runs {mine}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
