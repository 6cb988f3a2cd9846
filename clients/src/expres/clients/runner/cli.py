"""`expres experiment`: argparse only at import; the handler imports the simulator and SDK when it runs."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from expres.schemas import defaults
from expres.schemas.jobs import ADAPTATION_METHODS

DEFAULT_INFERENCE_URL = defaults.INFERENCE_URL
DEFAULT_MEMORY_URL = defaults.MEMORY_URL


def register(tree: Any) -> None:
    parser = tree.command(
        "experiment",
        "reproduce the paper's tables through the services: base vs each adaptation method, "
        "in-distribution, OOD and source (reports/<run-id>/)",
        _run,
    )
    scale = parser.add_argument_group("scale")
    scale.add_argument(
        "--quick", action="store_true", help="one seed, fewer episodes (<= 15 min on 2 CPU cores)"
    )
    scale.add_argument(
        "--seeds", type=int, default=None, help="experiment seeds (default 3; quick: 1; paper: 5)"
    )
    scale.add_argument(
        "--sweep",
        choices=("beta", "k"),
        default=None,
        help="sensitivity sweep of `full` instead of the ablations",
    )
    scale.add_argument("--tasks", default=None, help="comma-separated subset of the five tasks")
    scale.add_argument(
        "--methods",
        default=None,
        help=f"comma-separated subset of {','.join(reversed(ADAPTATION_METHODS))}",
    )
    for flag, name in (
        ("--source-demos", "source_demos_per_task"),
        ("--demos", "target_demos"),
        ("--attempts", "attempts_per_task"),
        ("--eval-in", "eval_in_distribution"),
        ("--eval-ood", "eval_ood"),
        ("--eval-source", "eval_source"),
        ("--probes", "retrieval_probes_per_task"),
    ):
        scale.add_argument(flag, dest=name, type=int, default=None, help=f"override the preset's {name}")
    parser.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="KEY=JSON",
        help="adaptation hyper-parameter for every job, e.g. --override epochs=1 (repeatable)",
    )
    parser.add_argument(
        "--variant",
        action="append",
        nargs="+",
        default=[],
        metavar="ARG",
        help="one more adapted model, METHOD@NAME KEY=JSON ... (its overrides on top of --override), "
        "trained on the same data and evaluated on the same layouts as the methods, e.g. "
        "--variant full@d3 demo_weight=3 (repeatable)",
    )
    scale.add_argument(
        "--online",
        nargs="?",
        type=int,
        const=4,
        default=0,
        metavar="K",
        help="the online loop (paper 4.5): K adaptation cycles (default 4) of attempts in target -> "
        "outcomes -> trigger -> adaptation -> the new adapter serves the next round; methods naive,full",
    )
    parser.add_argument(
        "--routing",
        choices=("routed", "global"),
        default="routed",
        help="routed: evaluation episodes name no site and the memory routes them (what a fleet sees, "
        "default); global: every episode names the adapted site, one adapter serving everywhere",
    )
    parser.add_argument(
        "--steer",
        default=None,
        metavar="MODELS",
        help="comma-separated models (base, full, naive, ...) evaluated once more with every query "
        "steered by the site's stored successes, after the site's data is stored (`base+steer`, ...)",
    )
    parser.add_argument(
        "--steering-mode",
        choices=("on", "auto"),
        default="on",
        help="how the --steer arms are steered: on (every query) or auto (the service steers a site whose "
        "recent outcomes are below its threshold)",
    )
    parser.add_argument(
        "--steering",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a steering setting of the run's inference service (weight, k, min_similarity, "
        "sigma_bins, agreement); repeatable",
    )
    parser.add_argument(
        "--online-promotion",
        choices=("canary", "gate"),
        default="canary",
        help="how a gate-passed online adapter comes to serve: canary (half the next round's episodes "
        "until their outcomes decide, default) or gate (at once)",
    )
    parser.add_argument(
        "--online-anchors",
        choices=("site", "cycle"),
        default=None,
        help="what an online adaptation trains on: the last round's episodes (cycle, the paper's, default) "
        "or every episode of the site so far (site)",
    )
    parser.add_argument(
        "--takeover-after",
        type=int,
        default=None,
        metavar="STEPS",
        help="an operator takes over every stored attempt at the site that has not succeeded within "
        "STEPS control steps (a failure of the robot); the scripted expert drives on from there and a "
        "completed takeover is stored as a demonstration (default: no operator)",
    )
    parser.add_argument(
        "--takeover-drift",
        type=int,
        default=None,
        metavar="STEPS",
        help="the operator also takes over as soon as the robot has, STEPS steps in a row, moved against "
        "the expert's direction or held the gripper the other way (default: only --takeover-after)",
    )
    scale.add_argument(
        "--demo-frame-every",
        type=int,
        default=None,
        help="post every n-th frame of a demonstration (default: the preset's)",
    )
    parser.add_argument(
        "--adaptation-preset",
        choices=("default", "paper"),
        default="default",
        help="default: the hyper-parameters the checkpoint carries (tuned for it); paper: the paper's 7B recipe",
    )
    parser.add_argument(
        "--seed-plan",
        choices=("evaluation", "validation"),
        default="evaluation",
        help="validation: layouts disjoint from the reported evaluation plan's, for tuning presets",
    )
    parser.add_argument(
        "--replan-every",
        default=None,
        metavar="R",
        help="receding horizon: re-query every R steps (default: as each answer's execute_steps says, "
        "the checkpoint's horizon); 'ensemble': a query at every step, each step's action the mean of "
        "what every chunk predicted for it (ACT's temporal ensembling)",
    )
    parser.add_argument(
        "--run-id", default=None, help="reports/<run-id>/; an existing run with this id is resumed"
    )
    parser.add_argument("--reports-dir", type=Path, default=Path("reports"))
    parser.add_argument(
        "--state-dir", type=Path, default=Path("runs"), help="service state of a stack started for the run"
    )
    parser.add_argument(
        "--inference-url", default=os.environ.get("EXPRES_INFERENCE_URL", DEFAULT_INFERENCE_URL)
    )
    parser.add_argument("--memory-url", default=os.environ.get("EXPRES_MEMORY_URL", DEFAULT_MEMORY_URL))
    parser.add_argument(
        "--api-key", default=os.environ.get("EXPRES_API_KEY"), help="bearer token (EXPRES_API_KEY)"
    )
    parser.add_argument(
        "--services",
        choices=("auto", "never", "always"),
        default="auto",
        help="auto: use running services, else start them for the run; never: only running ones; "
        "always: start a private stack (free ports)",
    )
    parser.add_argument(
        "--videos", type=int, default=None, help="rollout videos per evaluated model (first tasks)"
    )
    parser.add_argument(
        "--keep-rollouts",
        action="store_true",
        help="keep every evaluation episode in reports/RUN/rollouts as a LeRobotDataset v3 (docs/data.md)",
    )
    parser.add_argument(
        "--adaptation-timeout", type=float, default=900.0, help="seconds to wait for one adaptation"
    )
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="rewrite results.md and figures from results.json (or a packed results.json.gz)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _overrides(pairs: list[str]) -> dict[str, Any]:
    values: dict[str, Any] = {}
    for pair in pairs:
        name, sep, raw = pair.partition("=")
        if not sep or not name:
            raise SystemExit(f"--override expects KEY=VALUE, got {pair!r}")
        try:
            values[name] = json.loads(raw)
        except json.JSONDecodeError:
            values[name] = raw
    return values


def _variants(groups: list[list[str]]) -> dict[str, dict[str, Any]]:
    variants: dict[str, dict[str, Any]] = {}
    for model, *pairs in groups:
        if model in variants:
            raise SystemExit(f"--variant {model} is given twice")
        variants[model] = _overrides(pairs)
    return variants


def _steering(pairs: list[str]) -> dict[str, float]:
    values: dict[str, float] = {}
    for pair in pairs:
        name, sep, raw = pair.partition("=")
        try:
            values[name] = float(raw)
        except ValueError:
            sep = ""
        if not sep or not name:
            raise SystemExit(f"--steering expects NAME=NUMBER, got {pair!r}")
    return values


def config_from_args(args: argparse.Namespace) -> Any:
    import dataclasses

    from expres.clients.runner.config import ONLINE_METHODS, preset

    changes: dict[str, Any] = {
        "adaptation_timeout_s": args.adaptation_timeout,
        "overrides": _overrides(args.override),
        "sweep": args.sweep,
        "adaptation_preset": args.adaptation_preset,
        "seed_plan": args.seed_plan,
    }
    if args.replan_every is not None:
        changes["replan_every"] = int(args.replan_every) if args.replan_every.isdigit() else args.replan_every
    if args.seeds is not None:
        changes["seeds"] = args.seeds
    if args.tasks:
        changes["tasks"] = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    if args.methods:
        changes["methods"] = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    if args.videos is not None:
        changes["videos"] = args.videos
    if args.keep_rollouts:
        changes["keep_rollouts"] = True
    if args.online:
        changes["online_cycles"] = args.online
        changes.setdefault("methods", ONLINE_METHODS)
    if args.online_anchors is not None:
        changes["online_anchors"] = args.online_anchors
    if args.online_promotion != "canary":
        changes["online_promotion"] = args.online_promotion
    if args.routing != "routed":
        changes["routing"] = args.routing
    if args.steer:
        changes["steer"] = tuple(m.strip() for m in args.steer.split(",") if m.strip())
    if args.steering:
        changes["steering"] = _steering(args.steering)
    if args.steering_mode != "on":
        changes["steering_mode"] = args.steering_mode
    if args.demo_frame_every is not None:
        changes["demo_frame_every"] = args.demo_frame_every
    if args.takeover_after is not None:
        changes["takeover_after"] = args.takeover_after
    if args.takeover_drift is not None:
        changes["takeover_drift"] = args.takeover_drift
    if args.variant:
        changes["variants"] = _variants(args.variant)
    config = preset("quick" if args.quick else "full", **changes)
    counts = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(config.counts)
        if getattr(args, f.name) is not None
    }
    if counts:
        config = dataclasses.replace(config, counts=dataclasses.replace(config.counts, **counts))
    return config


def _run(args: argparse.Namespace) -> int:
    from expres.clients.runner.run import report_only, run_experiment

    try:
        config = config_from_args(args)
    except ValueError as exc:
        raise SystemExit(f"expres experiment: {exc}") from exc
    if args.report_only:
        if not args.run_id:
            raise SystemExit("--report-only needs --run-id")
        return report_only(args.reports_dir / args.run_id)
    return run_experiment(config, args)
