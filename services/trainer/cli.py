"""`expres serve trainer` (argparse only at import)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from schemas import defaults
from services.common.serve import add_serve_arguments

if TYPE_CHECKING:
    from clients.cli import CommandTree


def _serve(args: argparse.Namespace) -> int:
    from services.common.serve import run_service
    from services.trainer.config import TrainerSettings
    from services.trainer.main import SERVICE, create_app

    return run_service(SERVICE, TrainerSettings.model_validate({}), create_app, args)  # type: ignore[arg-type]


def register(tree: CommandTree) -> None:
    serve = tree.serve(
        "trainer", "a trainer worker: claims adaptation jobs, runs Algorithm 1, publishes adapters", _serve
    )
    add_serve_arguments(serve, defaults.TRAINER_PORT)
