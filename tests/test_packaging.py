"""The install layout: the three folders install under the `expres` namespace, and the package list that
pyproject.toml must spell out (setuptools finds nothing under a mapped name) is every folder of them."""

from __future__ import annotations

from pathlib import Path

from setuptools import find_namespace_packages
from setuptools.config.pyprojecttoml import read_configuration  # tomllib is 3.11+

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("schemas", "clients", "services")


def _pyproject() -> dict:
    return read_configuration(ROOT / "pyproject.toml", expand=False)


def _setuptools_config() -> dict:
    return _pyproject()["tool"]["setuptools"]


def test_each_folder_installs_under_the_expres_namespace() -> None:
    assert _setuptools_config()["package-dir"] == {f"expres.{folder}": folder for folder in FOLDERS}


def test_the_package_list_is_every_folder_with_code_or_data() -> None:
    found = find_namespace_packages(where=str(ROOT), include=[f"{folder}*" for folder in FOLDERS])
    # What setuptools would have found by itself, with caches and build output left out.
    on_disk = {f"expres.{name}" for name in found if "__pycache__" not in name}
    assert sorted(_setuptools_config()["packages"]) == sorted(on_disk)


def test_the_entry_point_names_the_namespaced_cli() -> None:
    scripts = _pyproject()["project"]["scripts"]
    assert scripts == {"expres": "expres.clients.cli:main"}
