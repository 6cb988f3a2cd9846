"""The layering contract of docs/architecture.md: what each layer of our code may import.

Every import counts, at module scope or inside a function, under TYPE_CHECKING or not, and so does every
string constant that names one of our modules (a lazy map, the CLI's command modules): a string is no
way around a layer.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "clients", "services")
MODULE_NAME = re.compile(r"^(schemas|clients|services)(\.[a-z_][a-z0-9_]*)+$")

# layer -> the layers it may import (its own included). Lowest first.
ALLOWED: dict[str, set[str]] = {
    "schemas": {"schemas"},
    "sdk": {"sdk", "schemas"},
    "sim": {"sim"},  # the simulator stands alone
    "runtime": {"runtime", "sdk", "schemas"},  # the robot side: receding horizon, the SDK binding
    "supervisor": {"supervisor", "schemas"},  # child processes, standard library only
    "common": {"common", "schemas"},
    "model": {"model", "common", "schemas"},  # services.policy: neither the simulator nor a service
    "memory": {"memory", "common", "schemas"},
    "inference": {"inference", "model", "common", "sdk", "schemas"},
    "trainer": {"trainer", "model", "common", "sdk", "schemas"},
    # Workflows drive the simulator with the model, or the services over HTTP; nothing imports them.
    "workflows": {"workflows", "model", "common", "sim", "runtime", "schemas"},
    "runner": {"runner", "sdk", "sim", "runtime", "supervisor", "schemas"},
    "benchmarks": {
        "benchmarks",
        "memory",
        "inference",
        "trainer",
        "model",
        "common",
        "sim",
        "runtime",
        "supervisor",
        "sdk",
        "schemas",
    },
    "cli": {
        "cli",
        "benchmarks",
        "workflows",
        "runner",
        "memory",
        "inference",
        "trainer",
        "model",
        "common",
        "sim",
        "runtime",
        "supervisor",
        "sdk",
        "schemas",
    },
}

PREFIX_LAYERS = (  # the first match wins
    ("schemas", "schemas"),
    ("clients.sdk", "sdk"),
    ("clients.sim", "sim"),
    ("clients.runtime", "runtime"),
    ("clients.supervisor", "supervisor"),
    ("clients.pg_cluster", "supervisor"),  # a throw-away PostgreSQL, like the services: a child process
    ("clients.runner", "runner"),
    ("services.common", "common"),
    ("services.policy", "model"),
    ("services.memory", "memory"),
    ("services.inference", "inference"),
    ("services.trainer", "trainer"),
    ("services.workflows", "workflows"),
    ("services.benchmarks", "benchmarks"),
)


# Strings that name a module without importing it: the supervisor runs `python -m clients.cli serve` in
# a child process.
NOT_IMPORTS = {("clients.supervisor", "clients.cli")}


def layer_of(module: str) -> str:
    """The CLI layer holds every `cli` module (argparse registrations and their handlers) and `expres up`."""
    if module in ("clients.cli", "clients.up") or module.endswith(".cli"):
        return "cli"
    for prefix, layer in PREFIX_LAYERS:
        if module == prefix or module.startswith(prefix + "."):
            return layer
    raise AssertionError(f"{module} belongs to no layer: add it to tests/test_layers.py and the map")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(source: str) -> Iterator[str]:
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and MODULE_NAME.match(node.value):
            yield node.value


def project_imports() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            # A bare top-level package (`clients`, `services`) is a namespace, not a layer.
            ours = {name for name in imports_of(path.read_text()) if name.split(".")[0] in PACKAGES}
            if module_name(path) not in ("clients", "services"):
                graph[module_name(path)] = ours - {"clients", "services"}
    return graph


def violations(graph: Mapping[str, set[str]]) -> list[str]:
    found = []
    for module, imported in sorted(graph.items()):
        layer = layer_of(module)
        for name in sorted(imported):
            if (module, name) in NOT_IMPORTS:
                continue
            target = layer_of(name)
            if target not in ALLOWED[layer]:
                found.append(f"{module} ({layer}) imports {name} ({target})")
    return found


def test_every_import_follows_the_layers() -> None:
    graph = project_imports()
    assert len(graph) > 100  # the scan found the code
    assert violations(graph) == []


def test_a_bad_import_is_caught() -> None:
    graph = project_imports()
    graph["services.policy.model"] = graph["services.policy.model"] | {"clients.sim.env"}
    graph["services.inference.service"] = graph["services.inference.service"] | {"services.trainer.gate"}
    graph["clients.sim.env"] = graph["clients.sim.env"] | {"schemas.memory"}
    assert violations(graph) == [
        "clients.sim.env (sim) imports schemas.memory (schemas)",
        "services.inference.service (inference) imports services.trainer.gate (trainer)",
        "services.policy.model (model) imports clients.sim.env (sim)",
    ]


def test_string_imports_count() -> None:
    source = 'import importlib\nimportlib.import_module("services.trainer.gate")\n'
    assert "services.trainer.gate" in set(imports_of(source))


def test_nothing_imports_a_workflow_or_a_benchmark_from_below() -> None:
    graph = project_imports()
    for module, imported in graph.items():
        if layer_of(module) in ("cli", "workflows", "benchmarks", "runner"):
            continue
        assert not {layer_of(name) for name in imported} & {"workflows", "benchmarks", "runner"}, module
