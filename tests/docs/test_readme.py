"""The docs promise things that can drift: the configuration table (docs/configuration.md), the endpoint
tables (docs/api.md) and the README's two commands."""

from pathlib import Path

from expres.services.cli import api_markdown, configuration_markdown

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
CONFIGURATION = (ROOT / "docs" / "configuration.md").read_text()
API = (ROOT / "docs" / "api.md").read_text()


def test_configuration_table_matches_the_settings_classes():
    # Regenerate with `expres config` when a setting changes.
    assert configuration_markdown() in CONFIGURATION


def test_endpoint_tables_match_the_services_openapi():
    # Regenerate with `expres api` when a route changes.
    assert api_markdown() in API


def test_ci_runs_exactly_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    command = "./scripts/setup.sh && ./scripts/test.sh"
    assert command in README
    assert command in ci


def test_main_command_is_documented_and_exists():
    assert "./scripts/quickstart.sh" in README
    assert (ROOT / "scripts" / "quickstart.sh").stat().st_mode & 0o111
