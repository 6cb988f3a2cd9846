"""`expres sim tasks|domains|rollout|picture`.

Module scope imports argparse-level things only; MuJoCo loads inside the handlers.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

POLICIES = ("expert", "random")


def register(tree: Any) -> None:
    sim = tree.command("sim", "MuJoCo Franka Panda tabletop simulator", _usage)
    sub = tree.subcommands("sim", sim)

    tasks = sub.add_parser("tasks", help="list the tasks and their instructions")
    tasks.add_argument("--json", action="store_true", help="print one JSON object")
    tasks.set_defaults(func=_tasks)

    domains = sub.add_parser("domains", help="list the preset domains")
    domains.add_argument("--json", action="store_true", help="print one JSON object")
    domains.set_defaults(func=_domains)

    rollout = sub.add_parser("rollout", help="run episodes and print per-task success counts")
    rollout.add_argument("--task", default="all", help="a task name or 'all'")
    rollout.add_argument("--domain", default="source", help="a preset name or a .json/.yaml domain file")
    rollout.add_argument("--policy", default="expert", choices=POLICIES)
    rollout.add_argument("--episodes", type=_positive_int, default=10)
    rollout.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED + i")
    rollout.add_argument(
        "--noise", type=float, default=0.0, help="executed-motion noise, fraction of the bound"
    )
    rollout.add_argument("--image-size", type=_positive_int, default=224)
    rollout.add_argument(
        "--render-quality",
        choices=("fast", "full"),
        default=None,
        help="default: full when writing a video, fast otherwise",
    )
    rollout.add_argument(
        "--video",
        default=None,
        help="write the episodes to PATH (.mp4 or .gif); "
        "with --task all one file per task, named PATH_STEM-TASK.EXT",
    )
    rollout.add_argument("--json", action="store_true", help='print {"results": {task: {...}}}')
    rollout.set_defaults(func=_rollout)

    picture = sub.add_parser(
        "picture", help="save the camera image of a task's first steps in a domain (PNG)"
    )
    picture.add_argument("--task", default="place_mug_in_bowl")
    picture.add_argument("--domain", default="source", help="a preset name or a .json/.yaml domain file")
    picture.add_argument("--seed", type=int, default=0)
    picture.add_argument("--steps", type=int, default=0, help="expert steps to take before the picture")
    picture.add_argument("--image-size", type=_positive_int, default=256)
    picture.add_argument("--render-quality", choices=("fast", "full"), default="full")
    picture.add_argument("--out", required=True, help="PNG path")
    picture.set_defaults(func=_picture)


def _usage(args: argparse.Namespace) -> int:
    print("usage: expres sim {tasks,domains,rollout,picture,record} ...  (expres sim SUBCOMMAND --help)")
    return 2


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _tasks(args: argparse.Namespace) -> int:
    from expres.clients.sim.tasks import TASKS

    rows = {name: {"instruction": t.instruction, "objects": list(t.roles)} for name, t in TASKS.items()}
    if args.json:
        print(json.dumps({"tasks": rows}))
    else:
        for name, row in rows.items():
            print(f"{name:<22} {row['instruction']!r}  objects: {', '.join(row['objects'])}")
    return 0


def _domains(args: argparse.Namespace) -> int:
    from expres.clients.sim.domains import domain_names, load_domain

    rows = {name: load_domain(name).description for name in domain_names()}
    if args.json:
        print(json.dumps({"domains": rows}))
    else:
        for name, description in rows.items():
            print(f"{name:<16} {description}")
    return 0


def tasks_and_domain(task: str, domain: str) -> tuple[list[str], Any] | None:
    """`--task` (a name or "all") and `--domain` (a preset or a file) resolved, or None with the error
    printed (the command then exits 2)."""
    from expres.clients.sim.domains import DomainError, load_domain
    from expres.clients.sim.tasks import TaskError, get_task, task_names

    try:
        return (task_names() if task == "all" else [get_task(task).name]), load_domain(domain)
    except (TaskError, DomainError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None


def _rollout(args: argparse.Namespace) -> int:
    resolved = tasks_and_domain(args.task, args.domain)
    if resolved is None:
        return 2
    tasks, domain = resolved
    if args.noise < 0:
        print(f"error: --noise must be >= 0, got {args.noise}", file=sys.stderr)
        return 2
    from expres.clients.sim.runs import rollout_tasks

    results = rollout_tasks(
        tasks,
        domain,
        args.policy,
        args.episodes,
        args.seed,
        args.noise,
        args.image_size,
        args.render_quality or ("full" if args.video else "fast"),
        args.video,
        progress=None if args.json else print,
    )
    if args.json:
        print(json.dumps({"domain": domain.name, "policy": args.policy, "results": results}))
    return 0


def _picture(args: argparse.Namespace) -> int:
    from expres.clients.sim.domains import DomainError
    from expres.clients.sim.tasks import TaskError

    try:
        from expres.clients.sim.runs import save_picture

        path = save_picture(
            args.task, args.domain, args.seed, args.steps, args.image_size, args.render_quality, args.out
        )
    except (TaskError, DomainError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(path)
    return 0
