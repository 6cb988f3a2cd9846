"""`expres serve trainer` (argparse only at import)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from expres.schemas import defaults
from expres.services.common.serve import add_serve_arguments

if TYPE_CHECKING:
    from expres.clients.cli import CommandTree


def _serve(args: argparse.Namespace) -> int:
    from expres.services.common.serve import run_service
    from expres.services.trainer.config import TrainerSettings
    from expres.services.trainer.main import SERVICE, create_app

    return run_service(SERVICE, TrainerSettings.model_validate({}), create_app, args)  # type: ignore[arg-type]


def register(tree: CommandTree) -> None:
    serve = tree.serve(
        "trainer", "a trainer worker: claims adaptation jobs, runs Algorithm 1, publishes adapters", _serve
    )
    add_serve_arguments(serve, defaults.TRAINER_PORT)
