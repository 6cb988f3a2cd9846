"""`expres serve inference` (argparse only at import)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from expres.schemas import defaults
from expres.services.common.serve import add_serve_arguments

if TYPE_CHECKING:
    from expres.clients.cli import CommandTree


def _serve(args: argparse.Namespace) -> int:
    from expres.services.common.serve import run_service
    from expres.services.inference.config import InferenceSettings
    from expres.services.inference.main import SERVICE, create_app

    settings = InferenceSettings.model_validate({})  # from EXPRES_* variables
    if settings.torch_threads is not None:
        import torch

        torch.set_num_threads(settings.torch_threads)
    return run_service(SERVICE, settings, create_app, args)  # type: ignore[arg-type]


def register(tree: CommandTree) -> None:
    serve = tree.serve(
        "inference", "the inference service (actions, outcomes, adaptations, adapters)", _serve
    )
    add_serve_arguments(serve, defaults.INFERENCE_PORT)
