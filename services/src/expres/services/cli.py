"""`expres config` and `expres api`: every `EXPRES_` setting of every service, and every endpoint, as the
tables of docs/configuration.md and docs/api.md.

Both are generated from the code (the settings classes, the apps' OpenAPI documents) so that the docs
cannot drift: tests/docs compares them.
"""

from __future__ import annotations

import argparse
import json

from pydantic_core import PydanticUndefined
from pydantic_settings import BaseSettings


def register(cli) -> None:
    cli.command("config", "print every EXPRES_ setting with its default (markdown table)", _print_table)
    cli.command("api", "print every endpoint of the three services (markdown tables)", _print_api)


def _print_api(_: argparse.Namespace) -> int:
    print(api_markdown())
    return 0


def api_markdown() -> str:
    """Per service: method, path, the roles it admits besides admin, what it does, the status codes it
    answers (from its OpenAPI document; 401, 403, 413, 422 and 503 apply to every route and are listed
    once)."""
    import tempfile
    from pathlib import Path

    from expres.services.inference.config import InferenceSettings
    from expres.services.inference.main import create_app as inference_app
    from expres.services.memory.config import MemorySettings
    from expres.services.memory.main import create_app as memory_app
    from expres.services.trainer.config import TrainerSettings
    from expres.services.trainer.main import create_app as trainer_app

    common = {"401", "403", "413", "422", "503"}
    sections = []
    with tempfile.TemporaryDirectory() as directory:  # the apps are built, never started
        data = Path(directory)
        apps = (
            ("inference", inference_app(InferenceSettings(data_dir=data))),
            ("memory", memory_app(MemorySettings(data_dir=data))),
            ("trainer", trainer_app(TrainerSettings(data_dir=data))),
        )
        for service, app in apps:
            lines = [
                f"### {service}",
                "",
                "| method | path | roles | what it does | answers |",
                "| --- | --- | --- | --- | --- |",
            ]
            for path, operations in app.openapi()["paths"].items():
                for method, operation in operations.items():
                    codes = sorted(set(operation.get("responses", {})) - common)
                    summary = (operation.get("summary") or "").replace("|", "\\|")
                    roles = [r for r in operation.get("x-expres-roles", ["(open)"]) if r != "admin"]
                    who = ", ".join(roles) or "admin only"
                    lines.append(f"| {method.upper()} | `{path}` | {who} | {summary} | {', '.join(codes)} |")
            sections.append("\n".join(lines))
    return "\n\n".join(sections)


def _print_table(_: argparse.Namespace) -> int:
    print(configuration_markdown())
    return 0


def settings_classes() -> tuple[tuple[str, type[BaseSettings]], ...]:
    """(service, settings class) in the order docs/configuration.md lists them."""
    from expres.services.inference.config import InferenceSettings
    from expres.services.memory.config import MemorySettings
    from expres.services.trainer.config import TrainerSettings

    return (("memory", MemorySettings), ("inference", InferenceSettings), ("trainer", TrainerSettings))


def _default_text(field) -> str:
    if field.default is PydanticUndefined or field.default is None:
        if field.default_factory is None:
            return "unset"
        value = field.default_factory()
        # A factory that builds a container is a fixed default; anything else (an id) is per process.
        return json.dumps(value) if isinstance(value, (dict, list)) else "generated"
    value = field.default
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (dict, list)):
        return json.dumps(value)
    return str(value)


def configuration_rows() -> list[tuple[str, str, str, str]]:
    """(variable, services, default, description) per setting; a setting shared by several services
    is one row, with each service's default where they differ."""
    from expres.services.common.settings import ServiceSettings

    shared_descriptions = {name: field.description for name, field in ServiceSettings.model_fields.items()}
    defaults: dict[str, dict[str, str]] = {}
    descriptions: dict[str, str] = {}
    for service, settings_class in settings_classes():
        prefix = settings_class.model_config.get("env_prefix", "")
        for name, field in settings_class.model_fields.items():
            variable = f"{prefix}{name}".upper()
            defaults.setdefault(variable, {})[service] = _default_text(field)
            description = descriptions.setdefault(variable, field.description or "")
            if description != (field.description or ""):
                descriptions[variable] = shared_descriptions.get(name) or description
    rows = []
    for variable, per_service in defaults.items():
        values = set(per_service.values())
        default = (
            f"`{values.pop()}`"
            if len(values) == 1
            else ", ".join(f"{service}: `{value}`" for service, value in per_service.items())
        )
        description = descriptions[variable].replace("|", "\\|").replace("\n", " ")
        rows.append((variable, ", ".join(per_service), default, description))
    return rows


def configuration_markdown() -> str:
    lines = ["| variable | services | default | meaning |", "| --- | --- | --- | --- |"]
    for variable, services, default, description in configuration_rows():
        lines.append(f"| `{variable}` | {services} | {default} | {description} |")
    return "\n".join(lines)
