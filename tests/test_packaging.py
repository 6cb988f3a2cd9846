"""The install layout: each top-level folder is a src tree whose path is its import name, so any tool
that resolves imports by path (mypy, an editor, grep, an import graph) finds `expres.*` in a clean
clone, and the wheel is exactly those trees."""

from __future__ import annotations

import subprocess
import sys
from importlib.machinery import SOURCE_SUFFIXES, FileFinder, SourceFileLoader
from pathlib import Path

import pytest

try:
    import tomllib
except ImportError:  # Python 3.10: mypy's dependency, in the dev install
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("schemas", "clients", "services")
SRC_ROOTS = [str(ROOT / folder / "src") for folder in FOLDERS]
LOADERS = [(SourceFileLoader, SOURCE_SUFFIXES)]


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _tracked(folder: str) -> list[str]:
    listed = subprocess.run(["git", "ls-files", folder], cwd=ROOT, capture_output=True, text=True, check=True)
    return listed.stdout.split()


def _modules() -> dict[str, Path]:
    found = {}
    for root in SRC_ROOTS:
        for path in sorted(Path(root).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def locate(name: str, roots: list[str]) -> str | None:
    """Where `name` is, found by path alone, level by level as the import system does (a package's
    `__init__.py`, a module's file, or a namespace's directories), without running any `__init__` or
    install hook: what an editor's or mypy's resolver does."""
    search, origin = roots, None
    parts = name.split(".")
    for depth in range(1, len(parts) + 1):
        portions: list[str] = []
        for directory in search:
            spec = FileFinder(directory, *LOADERS).find_spec(".".join(parts[:depth]))
            if spec is not None and spec.loader is not None:  # a module or a regular package
                portions, origin = list(spec.submodule_search_locations or []), spec.origin
                break
            if spec is not None:  # one portion of a namespace package
                portions += list(spec.submodule_search_locations or [])
                origin = None
        else:
            if not portions:
                return None
        search = portions
    return origin


@pytest.mark.parametrize("folder", FOLDERS)
def test_every_tracked_file_of_a_folder_is_inside_its_src_tree(folder: str) -> None:
    outside = [f for f in _tracked(folder) if not f.startswith(f"{folder}/src/expres/{folder}/")]
    assert outside == []


def test_expres_is_a_namespace_that_no_folder_owns() -> None:
    assert [root for root in SRC_ROOTS if (Path(root) / "expres" / "__init__.py").exists()] == []


def test_every_module_is_found_by_its_path_from_the_src_trees_alone() -> None:
    modules = _modules()
    assert len(modules) > 150
    assert {name: locate(name, SRC_ROOTS) for name in modules} == {
        name: str(path) for name, path in modules.items()
    }


def test_a_name_with_no_file_is_not_found() -> None:
    assert locate("expres.services.memory.no_such_module", SRC_ROOTS) is None
    assert locate("expres.services.memory.store", [str(ROOT)]) is None  # the folders alone are not roots


def test_the_wheel_holds_exactly_the_tracked_files_of_the_src_trees() -> None:
    from hatchling.builders.wheel import WheelBuilder

    builder = WheelBuilder(str(ROOT))
    included = {Path(f.distribution_path).as_posix() for f in builder.recurse_included_files()}
    tracked = {
        Path(f).relative_to(f"{folder}/src").as_posix() for folder in FOLDERS for f in _tracked(folder)
    }
    assert included == tracked


def test_the_tools_read_the_same_src_trees() -> None:
    config = _pyproject()
    trees = [f"{folder}/src" for folder in FOLDERS]
    wheel = config["tool"]["hatch"]["build"]["targets"]["wheel"]
    assert wheel["packages"] == [f"{tree}/expres" for tree in trees]
    assert wheel["dev-mode-dirs"] == trees  # the editable install: a .pth of the trees, no import hook
    assert config["tool"]["mypy"]["mypy_path"] == trees
    assert config["tool"]["mypy"]["files"] == trees
    assert config["tool"]["pyright"]["extraPaths"] == trees


def test_the_entry_point_names_the_namespaced_cli() -> None:
    assert _pyproject()["project"]["scripts"] == {"expres": "expres.clients.cli:main"}
    assert locate("expres.clients.cli", SRC_ROOTS) is not None


def test_the_editable_install_is_a_plain_path_file() -> None:
    """An editable install adds the trees to sys.path (a .pth of directories), which editors read;
    no `import` line (an import hook) in any of this project's .pth files."""
    import site

    ours = [
        p
        for d in site.getsitepackages()
        for p in Path(d).glob("*.pth")
        if any(root in p.read_text() for root in SRC_ROOTS)
    ]
    if not ours:
        pytest.skip("not an editable install")
    for pth in ours:
        lines = [line for line in pth.read_text().splitlines() if line.strip()]
        assert all(not line.startswith("import") for line in lines), pth
        assert set(lines) <= set(SRC_ROOTS), pth
    assert sys.path.index(SRC_ROOTS[0]) >= 0
