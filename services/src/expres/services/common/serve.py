"""What `expres serve NAME` runs. Module scope is argparse-only so CLI modules can import it cheaply."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from expres.schemas import defaults

if TYPE_CHECKING:
    from fastapi import FastAPI

    from expres.services.common.settings import ServiceSettings


def add_serve_arguments(parser: argparse.ArgumentParser, default_port: int) -> None:
    """`--host` and `--port`; when omitted, EXPRES_HOST / EXPRES_PORT or the service's defaults apply."""
    parser.add_argument(
        "--host", default=None, help=f"interface to bind (default: EXPRES_HOST or {defaults.HOST})"
    )
    parser.add_argument(
        "--port", type=int, default=None, help=f"port to listen on (default: EXPRES_PORT or {default_port})"
    )


LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")  # what counts as loopback, whatever the default host


def run_service(
    service: str,
    settings: ServiceSettings,
    create_app: Callable[[ServiceSettings], FastAPI],
    args: argparse.Namespace | None = None,
) -> int:
    """Runs the service in the foreground until SIGINT/SIGTERM; command-line host/port win over settings."""
    import uvicorn

    from expres.services.common.logs import configure_logging

    host = getattr(args, "host", None) or settings.host
    port = getattr(args, "port", None) or settings.port
    if not settings.authenticates and host not in LOOPBACK_HOSTS:
        print(
            f"error: the {service} service has no key (EXPRES_API_KEY or EXPRES_AUTH_KEYS) and would "
            f"accept anyone on {host}; set a key, or bind a loopback address ({', '.join(LOOPBACK_HOSTS)})",
            file=sys.stderr,
        )
        return 2
    configure_logging(service, settings.log_level)
    app = create_app(settings)
    certfile = None if settings.tls_certfile is None else str(settings.tls_certfile)
    keyfile = None if settings.tls_keyfile is None else str(settings.tls_keyfile)
    # log_config=None keeps the JSON logging configured above instead of uvicorn's own format.
    uvicorn.run(
        app,
        host=host,
        port=port,
        log_config=None,
        log_level=settings.log_level.lower(),
        timeout_graceful_shutdown=10,
        # A websocket message (an act stream's frame) has the request body's limit; beyond it the
        # connection closes with 1009, the protocol's "message too big".
        ws_max_size=settings.max_request_bytes,
        ssl_certfile=certfile,
        ssl_keyfile=keyfile,
    )
    return 0


def set_torch_threads(threads: int | None) -> None:
    """`--threads N` of a command: torch's intra-op threads for this process (None or 0: torch's choice)."""
    if threads:
        import torch

        torch.set_num_threads(threads)
