"""`expres serve inference` and `expres bench inference` (argparse only at import)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from services.common.serve import add_serve_arguments

if TYPE_CHECKING:
    from clients.cli import CommandTree

INFERENCE_PORT = 8000  # services.inference.config.INFERENCE_PORT, without importing pydantic-settings


def _serve(args: argparse.Namespace) -> int:
    from services.common.serve import run_service
    from services.inference.config import InferenceSettings
    from services.inference.main import SERVICE, create_app

    settings = InferenceSettings.model_validate({})  # from EXPRES_* variables
    if settings.torch_threads is not None:
        import torch

        torch.set_num_threads(settings.torch_threads)
    return run_service(SERVICE, settings, create_app, args)  # type: ignore[arg-type]


def _bench(args: argparse.Namespace) -> int:
    from services.inference.bench import run_benchmark

    return run_benchmark(args)


def register(tree: CommandTree) -> None:
    serve = tree.serve(
        "inference", "the inference service (actions, outcomes, adaptations, adapters)", _serve
    )
    add_serve_arguments(serve, INFERENCE_PORT)

    bench = tree.bench(
        "inference",
        "/v1/act latency (1 client) and throughput (8 clients) over loopback vs in-process",
        _bench,
    )
    bench.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    bench.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped one)")
    bench.add_argument("--requests", type=int, default=200, help="timed requests for the 1-client figures")
    bench.add_argument("--clients", type=int, default=8, help="concurrent clients for the throughput figure")
    bench.add_argument("--seconds", type=float, default=10.0, help="duration of each throughput run")
    bench.add_argument("--image-size", type=int, default=224, help="side of the square test frames")
    bench.add_argument(
        "--encoding",
        choices=("raw", "png"),
        default="raw",
        help="how frames are sent: raw pixels, as a camera gives them and the in-process baseline takes "
        "them (default), or PNG, whose decoding the server pays and the baseline does not",
    )
    bench.add_argument(
        "--threads", type=int, default=1, help="torch threads of the service and of the in-process baseline"
    )
    bench.add_argument(
        "--runs",
        type=int,
        default=1,
        help="repeat the measurement on the same services; prints each run and the median and range "
        "of the two target figures (this VM's run-to-run noise is several percent)",
    )
    bench.add_argument(
        "--workers",
        type=int,
        default=None,
        help="batch workers of the service (default: its EXPRES_BATCH_WORKERS default)",
    )
