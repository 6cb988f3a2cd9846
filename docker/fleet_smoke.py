"""The compose `fleet` profile under a failure, through the SDK (run on the host, in a venv with the
project's `[client]` extra; the admin key in EXPRES_API_KEY):

    python docker/fleet_smoke.py [--project compose-project-name] [--episodes 80]

A robot key is created through memory-1; robots then act and report outcomes through inference-1 and
inference-2 in turn, and halfway through, memory-1 is killed (`docker kill`). Every acknowledged
outcome must then be stored on memory-2 with the experiences its answer listed; 503s are retried after
their `Retry-After`, as a robot's runtime does. Exit status 0 only if all hold.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

from expres.clients.sdk import ExpresClient, ExpresError, MemoryClient, ServiceUnavailable, TransportError

MEMORY_1, MEMORY_2 = "http://127.0.0.1:8111", "http://127.0.0.1:8112"
INFERENCE = ("http://127.0.0.1:8100", "http://127.0.0.1:8101")


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--project", default=os.path.basename(os.getcwd()), help="compose project name")
    parser.add_argument("--episodes", type=int, default=80)
    args = parser.parse_args()
    admin = os.environ["EXPRES_API_KEY"]
    with MemoryClient(MEMORY_1, api_key=admin) as memory:
        robot_key = memory.create_key("fleet-smoke-robot", "robot").key
    frame = np.random.default_rng(0).integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
    acknowledged: dict[str, int] = {}
    refused, failed = 0, []
    started = time.monotonic()
    for n in range(args.episodes):
        if n == args.episodes // 2:
            subprocess.run(["docker", "kill", f"{args.project}_memory-1_1"], check=True, capture_output=True)
        episode = f"fleet-smoke-{n}"
        with ExpresClient(INFERENCE[n % 2], api_key=robot_key, wire_format="raw", timeout=30.0) as robot:
            try:
                for step in range(3):
                    robot.act("put the mug in the bowl", frame, episode_id=episode, step_index=4 * step)
                for _ in range(20):
                    try:
                        answer = robot.report_outcome(
                            episode, success=n % 2 == 0, executed_actions=np.zeros((12, 7)), task="smoke"
                        )
                        acknowledged[episode] = len(answer.experience_ids)
                        break
                    except ServiceUnavailable as refusal:
                        refused += 1
                        time.sleep(min(refusal.retry_after_s or 1.0, 2.0))
            except (ExpresError, TransportError) as error:
                failed.append(f"{episode}: {error}")
    with MemoryClient(MEMORY_2, api_key=admin) as memory:
        stored = {e: len(memory.list_experiences(episode_id=e, limit=100).items) for e in acknowledged}
    missing = [e for e, count in acknowledged.items() if stored.get(e) != count]
    print(
        f"fleet smoke: {args.episodes} episodes through both inference replicas, memory-1 killed before "
        f"episode {args.episodes // 2}; acknowledged {len(acknowledged)}, refused and retried {refused}, "
        f"failed {len(failed)} {failed[:3]}; stored on memory-2 as acknowledged: "
        f"{len(acknowledged) - len(missing)} of {len(acknowledged)}; {time.monotonic() - started:.1f} s"
    )
    return 1 if missing or failed or not acknowledged else 0


if __name__ == "__main__":
    sys.exit(main())
