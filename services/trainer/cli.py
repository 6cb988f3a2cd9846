"""`expres serve trainer` and `expres bench adapt` (argparse only at import)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from services.common.serve import add_serve_arguments

if TYPE_CHECKING:
    from clients.cli import CommandTree

TRAINER_PORT = 8002  # services.trainer.config.TRAINER_PORT, without importing pydantic-settings


def _serve(args: argparse.Namespace) -> int:
    from services.common.serve import run_service
    from services.trainer.config import TrainerSettings
    from services.trainer.main import SERVICE, create_app

    return run_service(SERVICE, TrainerSettings.model_validate({}), create_app, args)  # type: ignore[arg-type]


def _bench(args: argparse.Namespace) -> int:
    from services.trainer.bench import run_benchmark

    return run_benchmark(args)


def register(tree: CommandTree) -> None:
    serve = tree.serve(
        "trainer", "a trainer worker: claims adaptation jobs, runs Algorithm 1, publishes adapters", _serve
    )
    add_serve_arguments(serve, TRAINER_PORT)

    bench = tree.bench(
        "adapt", "wall time of one `full` adaptation on 12 demonstrations, queued to activated", _bench
    )
    bench.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    bench.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped one)")
    bench.add_argument("--demonstrations", type=int, default=12, help="demonstrations posted before adapting")
    bench.add_argument(
        "--failures", type=int, default=3, help="failed policy episodes posted (THCL negatives)"
    )
    bench.add_argument("--frames", type=int, default=10, help="query frames per episode (one per 4 actions)")
    bench.add_argument("--method", default="full", help="adaptation method")
    bench.add_argument(
        "--override", action="append", default=[], metavar="NAME=JSON", help="hyper-parameter override"
    )
    bench.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")
