"""`expres up`: the whole stack as child processes, healthy before it says so, stopped together.

Each service runs as `expres serve NAME` in its own process (`expres.clients.supervisor`) so a crash in one is
visible and the others are stopped with it.
"""

from __future__ import annotations

import argparse
import signal
from pathlib import Path

from expres.clients.supervisor import SERVICE_ORDER, ServiceProcess, Supervisor
from expres.schemas.defaults import DEFAULT_PORTS, HOST


def register(cli) -> None:
    parser = cli.command(
        "up", "start memory, inference and trainer; stop all on Ctrl-C or when one dies", run_up
    )
    parser.add_argument("--host", default=HOST)
    parser.add_argument("--memory-port", type=int, default=DEFAULT_PORTS["memory"])
    parser.add_argument("--inference-port", type=int, default=DEFAULT_PORTS["inference"])
    parser.add_argument("--trainer-port", type=int, default=DEFAULT_PORTS["trainer"])
    parser.add_argument("--data-dir", type=Path, default=None, help="memory data directory (EXPRES_DATA_DIR)")
    parser.add_argument(
        "--checkpoint", type=Path, default=None, help="base checkpoint (default: the shipped one)"
    )
    parser.add_argument(
        "--startup-timeout", type=float, default=120.0, help="seconds to wait for each /healthz"
    )


def run_up(args: argparse.Namespace) -> int:
    ports = {"memory": args.memory_port, "inference": args.inference_port, "trainer": args.trainer_port}
    env = {"EXPRES_MEMORY_URL": f"http://{args.host}:{ports['memory']}"}
    if args.data_dir is not None:
        env["EXPRES_DATA_DIR"] = str(args.data_dir)
    if args.checkpoint is not None:
        env["EXPRES_CHECKPOINT"] = str(args.checkpoint)
    services = [ServiceProcess(name, env, host=args.host, port=ports[name]) for name in SERVICE_ORDER]
    stack = Supervisor(services, args.startup_timeout)
    # Both signals stop the stack, also where a shell started `expres up` with SIGINT ignored.
    previous = {
        sig: signal.signal(sig, lambda *_: stack.request_stop()) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        return stack.run()
    finally:
        stack.stop_all()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
