"""`expres serve memory` and `expres bench memory` (argparse only at import; handlers import the rest)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from services.common.serve import add_serve_arguments

if TYPE_CHECKING:
    from clients.cli import CommandTree

MEMORY_PORT = 8001  # the same as services.memory.config.MEMORY_PORT, without importing pydantic-settings


def _serve(args: argparse.Namespace) -> int:
    from services.common.serve import run_service
    from services.memory.config import MemorySettings
    from services.memory.main import SERVICE, create_app

    return run_service(SERVICE, MemorySettings(), create_app, args)  # type: ignore[arg-type]


def _bench(args: argparse.Namespace) -> int:
    from services.memory.bench import run_benchmark

    return run_benchmark(args)


def register(tree: CommandTree) -> None:
    serve = tree.serve(
        "memory", "the memory service (experiences, retrieval, batches, jobs, adapters)", _serve
    )
    add_serve_arguments(serve, MEMORY_PORT)

    bench = tree.bench(
        "memory", "insert throughput, retrieve latency (in-process, HTTP, numpy), IVF recall", _bench
    )
    bench.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    bench.add_argument(
        "--sizes",
        default="50,10000,100000",
        help="buffer sizes N for the exact retrieval figures (comma-separated)",
    )
    bench.add_argument(
        "--approx-sizes",
        default="1000000",
        help="buffer sizes for the IVF index (comma-separated; empty string skips; 10^6 takes minutes)",
    )
    bench.add_argument(
        "--ivf-nlist", type=int, default=None, help="IVF cells (default 4 sqrt(N), at most 2048)"
    )
    bench.add_argument("--dim", type=int, default=1024, help="embedding dimension")
    bench.add_argument("--queries", type=int, default=200, help="timed queries per figure")
    bench.add_argument(
        "--inserts", type=int, default=2048, help="experiences inserted for the throughput figure"
    )
    bench.add_argument("--seed", type=int, default=0)
