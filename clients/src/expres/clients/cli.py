"""The `expres` command: one entry point that routes to each package's commands.

Each package contributes a module with ``register(cli: CommandTree)``. Those modules import only
argparse-level things at module scope; the handlers import torch, MuJoCo or FastAPI when they run, so
``expres --help`` stays fast and a client-only install can still run the commands it has.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

# Packages that contribute commands. A module that is missing from a partial install (for example the
# server packages on a robot that installed only `expres-vla[client,sim]`) is skipped.
COMMAND_MODULES = (
    "expres.clients.sim.cli",
    "expres.clients.data.cli",  # after the simulator's: it adds `expres sim record`
    "expres.services.cli",  # expres config, expres api: every service's settings and endpoints
    "expres.services.memory.cli",
    "expres.services.inference.cli",
    "expres.services.trainer.cli",
    "expres.services.workflows.cli",
    "expres.services.benchmarks.cli",
    "expres.clients.runner.cli",
    "expres.clients.sdk.cli",
    "expres.clients.up",
)

Handler = Callable[[argparse.Namespace], int | None]


class CommandTree:
    """Where packages hang their commands: top level, `expres serve NAME`, `expres bench NAME`."""

    def __init__(self, parser: argparse.ArgumentParser) -> None:
        self._top = parser.add_subparsers(dest="command", metavar="COMMAND")
        self._groups: dict[str, argparse._SubParsersAction] = {}
        for group, help_text in (
            ("serve", "run one service in the foreground"),
            ("bench", "benchmarks that print figures side by side"),
        ):
            group_parser = self._top.add_parser(group, help=help_text)
            self._groups[group] = group_parser.add_subparsers(dest=f"{group}_target", metavar="TARGET")
            group_parser.set_defaults(func=_usage_of(group_parser))

    def command(self, name: str, help: str, handler: Handler) -> argparse.ArgumentParser:
        parser = self._top.add_parser(name, help=help, description=help)
        parser.set_defaults(func=handler)
        return parser

    def subcommands(self, name: str, parser: argparse.ArgumentParser) -> argparse._SubParsersAction:
        """The subcommands of the command `name` (its parser), which other packages may extend."""
        action = parser.add_subparsers(dest=f"{name}_command", metavar="SUBCOMMAND")
        self._groups[name] = action
        return action

    def extend(self, command: str, name: str, help: str, handler: Handler) -> argparse.ArgumentParser:
        """Another package's subcommand `expres COMMAND NAME` (for example `expres sim record`)."""
        return self._sub(command, name, help, handler)

    def serve(self, name: str, help: str, handler: Handler) -> argparse.ArgumentParser:
        return self._sub("serve", name, help, handler)

    def bench(self, name: str, help: str, handler: Handler) -> argparse.ArgumentParser:
        return self._sub("bench", name, help, _stopping_children_on_sigterm(handler))

    def _sub(self, group: str, name: str, help: str, handler: Handler) -> argparse.ArgumentParser:
        parser = self._groups[group].add_parser(name, help=help, description=help)
        parser.set_defaults(func=handler)
        return parser


def _stopping_children_on_sigterm(handler: Handler) -> Handler:
    """A bench starts services as children in their own sessions: `kill` (or `timeout`) of the bench
    must stop them as Ctrl-C does, not leave them running."""

    def run(args: argparse.Namespace) -> int | None:
        from expres.clients.supervisor import sigterm_as_interrupt

        with sigterm_as_interrupt():
            return handler(args)

    return run


def _usage_of(parser: argparse.ArgumentParser) -> Handler:
    def show(_: argparse.Namespace) -> int:
        parser.print_help()
        return 2

    return show


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="expres", description="ExpReS-VLA service stack")
    tree = CommandTree(parser)
    for module_name in COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            # Only a missing package of this project (partial install) is tolerated, never a missing
            # dependency inside one, which would hide a real bug.
            if exc.name is not None and module_name.startswith(exc.name):
                continue
            raise
        module.register(tree)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    result = args.func(args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
