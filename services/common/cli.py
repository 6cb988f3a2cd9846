"""`expres config`: every `EXPRES_` setting of every service, as docs/configuration.md's table."""

from __future__ import annotations

import argparse


def register(cli) -> None:
    cli.command("config", "print every EXPRES_ setting with its default (markdown table)", _print_table)


def _print_table(_: argparse.Namespace) -> int:
    from services.common.config_table import configuration_markdown

    print(configuration_markdown())
    return 0
