"""`expres data import|export`: LeRobot datasets into the memory and the simulator's episodes out.

Module scope imports argparse-level things only; pyarrow, PyAV and MuJoCo load inside the handlers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from expres.schemas import defaults

if TYPE_CHECKING:
    from expres.clients.cli import CommandTree


def register(tree: CommandTree) -> None:
    data = tree.command("data", "LeRobot datasets in (as demonstrations) and out (docs/data.md)", _usage)
    sub = data.add_subparsers(dest="data_command", metavar="SUBCOMMAND")

    importing = sub.add_parser(
        "import",
        help="post a LeRobotDataset v3's episodes as demonstrations of a site",
        description="Reads and maps every selected episode first (nothing is posted if one cannot be), "
        "then posts each as a demonstration with the id lerobot:<dataset>:<episode>; episodes already "
        "stored are skipped, so an interrupted import resumes.",
    )
    importing.add_argument("dataset", type=Path, help="the dataset folder (meta/info.json inside)")
    importing.add_argument("--site", default=None, help="the site (domain) the episodes were recorded at")
    importing.add_argument("--camera", default=None, help="the camera feature (default: the only one)")
    importing.add_argument(
        "--task-map",
        default=None,
        metavar="JSON",
        help='dataset task string -> task name, as JSON ({"pick up the mug": "place_mug_in_bowl"})',
    )
    importing.add_argument("--mapping", type=Path, default=None, help="a mapping file (JSON, docs/data.md)")
    importing.add_argument("--episodes", default=None, help="a subset, for example 0-9,12 (default: all)")
    importing.add_argument(
        "--dataset-id", default=None, help="the dataset's part of episode ids (default: its folder name)"
    )
    importing.add_argument(
        "--frame-every", type=int, default=None, help="post the frame of every Nth step (default 1)"
    )
    importing.add_argument("--check", action="store_true", help="read and map everything, post nothing")
    importing.add_argument("--json", action="store_true", help="print the report as one JSON object")
    importing.add_argument("--url", default=os.environ.get("EXPRES_INFERENCE_URL", defaults.INFERENCE_URL))
    importing.add_argument(
        "--api-key", default=None, help="a robot or operator key (default: EXPRES_API_KEY)"
    )
    importing.set_defaults(func=_import)

    exporting = sub.add_parser(
        "export",
        help="write the simulator's expert demonstrations as a LeRobotDataset v3",
        description="The same as `expres sim record --format lerobot`. An experiment keeps its "
        "evaluation rollouts this way with `expres experiment --keep-rollouts`.",
    )
    exporting.add_argument("out", type=Path, help="the dataset folder to write (appended to if it is one)")
    add_record_arguments(exporting)
    exporting.set_defaults(func=run_record)

    record = tree.extend("sim", "record", "record the scripted expert's episodes as a dataset", run_record)
    record.add_argument("--format", choices=("lerobot",), default="lerobot", help="LeRobotDataset v3")
    record.add_argument("--out", type=Path, required=True, help="the dataset folder to write")
    add_record_arguments(record)


def add_record_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default="all", help="a task name or 'all'")
    parser.add_argument("--domain", default="source", help="a preset name or a .json/.yaml domain file")
    parser.add_argument("--episodes", type=int, default=12, help="successful episodes per task")
    parser.add_argument("--seed", type=int, default=0, help="episode seeds SEED, SEED+1, ...")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument(
        "--images",
        choices=("video", "image"),
        default="video",
        help="AV1 videos (LeRobot's default) or PNG in parquet",
    )


def _usage(args: argparse.Namespace) -> int:
    print("usage: expres data {import,export} ...  (expres data SUBCOMMAND --help)")
    return 2


def _import(args: argparse.Namespace) -> int:
    from expres.clients.data import DatasetError, DatasetMapping, import_lerobot
    from expres.clients.sdk import ExpresClient, ExpresError

    try:
        task_map = json.loads(args.task_map) if args.task_map else None
    except ValueError as exc:
        print(f"error: --task-map is not JSON ({exc})", file=sys.stderr)
        return 2
    api_key = args.api_key or os.environ.get("EXPRES_API_KEY")
    try:
        mapping = DatasetMapping.load(
            args.mapping, camera=args.camera, task_map=task_map, frame_every=args.frame_every
        )
        with ExpresClient(args.url, api_key=api_key, timeout=120.0) as client:
            report = import_lerobot(
                client,
                args.dataset,
                site=args.site,
                mapping=mapping,
                episodes=args.episodes,
                dataset_id=args.dataset_id,
                check_only=args.check,
                progress=not args.json,
            )
    except DatasetError as exc:
        print(f"error: {exc}; nothing was posted", file=sys.stderr)
        return 2
    except ExpresError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(report.to_dict()))
    elif args.check:
        print(f"{args.dataset}: every selected episode reads and maps; nothing was posted")
    else:
        print(
            f"{report.dataset}: {len(report.posted)} episodes posted ({report.experiences} experiences), "
            f"{len(report.skipped)} already stored, site {report.site or '(the service default)'}"
        )
        for job in report.adaptation_job_ids:
            print(f"adaptation job {job} queued by the trigger")
    return 0


def run_record(args: argparse.Namespace) -> int:
    """`expres data export` and `expres sim record --format lerobot`."""
    from expres.clients.data import record_expert
    from expres.clients.sim.cli import tasks_and_domain

    resolved = tasks_and_domain(args.task, args.domain)
    if resolved is None:
        return 2
    tasks, domain = resolved
    summary = record_expert(
        args.out, tasks, domain, args.episodes, args.seed, args.image_size, args.images, progress=print
    )
    print(f"wrote {summary['episodes']} episodes to {args.out} (LeRobotDataset v3)")
    return 0
