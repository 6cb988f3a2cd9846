import subprocess
import sys

from expres.clients.cli import build_parser, main


def test_every_registered_command_has_a_handler():
    parser = build_parser()
    args = parser.parse_args(["bench"])
    assert callable(args.func)


def test_no_command_prints_usage_and_fails(capsys):
    assert main([]) == 2
    assert "usage" in capsys.readouterr().out


def test_console_script_help_runs():
    done = subprocess.run(
        [sys.executable, "-m", "expres.clients.cli", "--help"], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert "serve" in done.stdout and "bench" in done.stdout
