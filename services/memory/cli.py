"""`expres serve memory` (argparse only at import; the handler imports the rest)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from schemas import defaults
from services.common.serve import add_serve_arguments

if TYPE_CHECKING:
    from clients.cli import CommandTree


def _serve(args: argparse.Namespace) -> int:
    from services.common.serve import run_service
    from services.memory.config import MemorySettings
    from services.memory.main import SERVICE, create_app

    return run_service(SERVICE, MemorySettings(), create_app, args)  # type: ignore[arg-type]


def register(tree: CommandTree) -> None:
    serve = tree.serve(
        "memory", "the memory service (experiences, retrieval, batches, jobs, adapters)", _serve
    )
    add_serve_arguments(serve, defaults.MEMORY_PORT)
