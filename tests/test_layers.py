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
PACKAGES = ("schemas", "clients", "services")  # the folders: src trees of expres.schemas, ...
NAMESPACE = "expres"
PROJECT_ROOTS = [[NAMESPACE, package] for package in PACKAGES]
MODULE_NAME = re.compile(r"^expres\.(schemas|clients|services)(\.[a-z_][a-z0-9_]*)+$")

# layer -> the layers it may import (its own included). Lowest first.
ALLOWED: dict[str, set[str]] = {
    "schemas": {"schemas"},
    "sdk": {"sdk", "schemas"},
    "sim": {"sim"},  # the simulator stands alone
    "runtime": {"runtime", "sdk", "schemas"},  # the robot side: receding horizon, the SDK binding
    "supervisor": {"supervisor", "schemas"},  # child processes, standard library only
    "common": {"common", "schemas"},
    "model": {"model", "common", "schemas"},  # expres.services.policy: neither the simulator nor a service
    "memory": {"memory", "common", "schemas"},
    "inference": {"inference", "model", "common", "sdk", "schemas"},
    "trainer": {"trainer", "model", "common", "sdk", "schemas"},
    # Workflows drive the simulator with the model, or the services over HTTP; nothing imports them.
    "workflows": {"workflows", "model", "common", "sim", "runtime", "schemas"},
    "data": {"data", "sdk", "sim", "schemas"},  # datasets in (through the SDK) and out (the simulator's)
    "runner": {"runner", "data", "sdk", "sim", "runtime", "supervisor", "schemas"},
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
        "data",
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
    ("expres.schemas", "schemas"),
    ("expres.clients.sdk", "sdk"),
    ("expres.clients.sim", "sim"),
    ("expres.clients.runtime", "runtime"),
    ("expres.clients.supervisor", "supervisor"),
    (
        "expres.clients.pg_cluster",
        "supervisor",
    ),  # a throw-away PostgreSQL, like the services: a child process
    ("expres.clients.runner", "runner"),
    ("expres.clients.data", "data"),
    ("expres.services.common", "common"),
    ("expres.services.policy", "model"),
    ("expres.services.memory", "memory"),
    ("expres.services.inference", "inference"),
    ("expres.services.trainer", "trainer"),
    ("expres.services.workflows", "workflows"),
    ("expres.services.benchmarks", "benchmarks"),
)


# Strings that name a module without importing it: the supervisor runs `python -m expres.clients.cli serve` in
# a child process.
NOT_IMPORTS = {("expres.clients.supervisor", "expres.clients.cli")}


def layer_of(module: str) -> str:
    """The CLI layer holds every `cli` module (argparse registrations and their handlers) and `expres up`."""
    if module in ("expres.clients.cli", "expres.clients.up") or module.endswith(".cli"):
        return "cli"
    for prefix, layer in PREFIX_LAYERS:
        if module == prefix or module.startswith(prefix + "."):
            return layer
    raise AssertionError(f"{module} belongs to no layer: add it to tests/test_layers.py and the map")


def module_name(path: Path) -> str:
    # Each folder is a src tree whose path is the import name: <folder>/src/expres/<folder>/...
    package = path.relative_to(ROOT).parts[0]
    parts = list(path.relative_to(ROOT / package / "src").with_suffix("").parts)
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
        for path in sorted((ROOT / package / "src").rglob("*.py")):
            # A bare package (`expres.clients`, `expres.services`) is a namespace, not a layer.
            bare = {f"{NAMESPACE}.clients", f"{NAMESPACE}.services"}
            ours = {name for name in imports_of(path.read_text()) if name.split(".")[:2] in PROJECT_ROOTS}
            if module_name(path) not in bare:
                graph[module_name(path)] = ours - bare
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
    graph["expres.services.policy.model"] = graph["expres.services.policy.model"] | {"expres.clients.sim.env"}
    graph["expres.services.inference.service"] = graph["expres.services.inference.service"] | {
        "expres.services.trainer.gate"
    }
    graph["expres.clients.sim.env"] = graph["expres.clients.sim.env"] | {"expres.schemas.memory"}
    assert violations(graph) == [
        "expres.clients.sim.env (sim) imports expres.schemas.memory (schemas)",
        "expres.services.inference.service (inference) imports expres.services.trainer.gate (trainer)",
        "expres.services.policy.model (model) imports expres.clients.sim.env (sim)",
    ]


def test_string_imports_count() -> None:
    source = 'import importlib\nimportlib.import_module("expres.services.trainer.gate")\n'
    assert "expres.services.trainer.gate" in set(imports_of(source))


def test_nothing_imports_a_workflow_or_a_benchmark_from_below() -> None:
    graph = project_imports()
    for module, imported in graph.items():
        if layer_of(module) in ("cli", "workflows", "benchmarks", "runner"):
            continue
        assert not {layer_of(name) for name in imported} & {"workflows", "benchmarks", "runner"}, module


def module_edges() -> dict[str, set[str]]:
    """Every import between the project's modules that runs, lazy ones included: `from pkg import mod`
    is an edge to `pkg.mod` when that is a module, else to `pkg` (a name its `__init__` defines)."""
    sources = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package / "src").rglob("*.py")):
            sources[module_name(path)] = path.read_text()
    edges: dict[str, set[str]] = {name: set() for name in sources}
    for name, source in sources.items():
        tree = ast.parse(source)
        # Imports for type checkers only (`if TYPE_CHECKING:`) never run, so they make no cycle.
        typing_only = {
            id(inner)
            for node in ast.walk(tree)
            if isinstance(node, ast.If)
            and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING")
            for statement in node.body
            for inner in ast.walk(statement)
        }
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            if isinstance(node, ast.Import):
                targets = {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                submodules = {f"{node.module}.{alias.name}" for alias in node.names}
                targets = (submodules & sources.keys()) or {node.module}
                if submodules - sources.keys():
                    targets.add(node.module)
            else:
                continue
            edges[name] |= {target for target in targets if target in sources and target != name}
    return edges


def cycles(edges: Mapping[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for target in sorted(edges.get(node, ())):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return found


def test_no_import_cycle_anywhere_lazy_imports_included() -> None:
    assert cycles(module_edges()) == []


def test_a_cycle_is_found() -> None:
    edges = module_edges()
    edges["expres.clients.runner.figures"] |= {"expres.clients.runner.report"}
    assert ["expres.clients.runner.figures", "expres.clients.runner.report"] in cycles(edges)


def test_the_plumbing_imports_no_service_not_even_from_a_cli_module() -> None:
    graph = module_edges()
    plumbing = [name for name in graph if name.startswith("expres.services.common")]
    assert plumbing
    for module in plumbing:
        assert {layer_of(name) for name in graph[module]} <= {"common", "schemas"}, module


def test_a_test_module_imports_shared_helpers_from_tests_support_only() -> None:
    """A suite's own helpers stay in its conftest (pytest's fixtures); what several suites share lives
    in tests/support/, never in another suite's module."""
    offenders = []
    for path in sorted((ROOT / "tests").rglob("*.py")):
        for name in imports_of(path.read_text()):
            if name.startswith("tests.") and not name.startswith("tests.support"):
                offenders.append(f"{path.relative_to(ROOT)} imports {name}")
    assert offenders == []
