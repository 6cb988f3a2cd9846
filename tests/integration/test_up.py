"""`expres up` as a user runs it: three healthy services, prefixed logs, and all stopped together."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from expres.clients.supervisor import free_port, http_status
from tests.support.processes import alive, children_of

pytestmark = pytest.mark.integration


class UpProcess:
    def __init__(self, tmp_path: Path) -> None:
        self.ports = {name: free_port() for name in ("memory", "inference", "trainer")}
        command = [
            sys.executable,
            "-m",
            "expres.clients.cli",
            "up",
            "--data-dir",
            str(tmp_path / "data"),
            "--memory-port",
            str(self.ports["memory"]),
            "--inference-port",
            str(self.ports["inference"]),
            "--trainer-port",
            str(self.ports["trainer"]),
        ]
        env = {**os.environ, "EXPRES_AUTO_ADAPT": "false", "PYTHONUNBUFFERED": "1"}
        # A shell starts background jobs with SIGINT ignored; `expres up` must still stop on it.
        self.process = subprocess.Popen(
            command,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.append(line)

    def wait_for_line(self, text: str, timeout_s: float = 240.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not any(text in line for line in self.lines):
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"no line with {text!r}; output:\n{''.join(self.lines[-40:])}")
            time.sleep(0.2)

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


@pytest.fixture
def up(tmp_path: Path):
    process = UpProcess(tmp_path)
    yield process
    process.close()


def test_up_starts_three_healthy_services_and_ctrl_c_stops_them_all(up: UpProcess):
    up.wait_for_line("all services healthy")
    for name, port in up.ports.items():
        assert http_status(f"http://127.0.0.1:{port}/healthz") == 200, name
    assert any(line.startswith("memory   | ") for line in up.lines), "service logs are streamed with a prefix"
    children = children_of(up.process.pid)
    assert len(children) == 3

    up.process.send_signal(signal.SIGINT)
    assert up.process.wait(timeout=60) == 0
    assert not any(alive(pid) for pid in children)
    for port in up.ports.values():
        assert http_status(f"http://127.0.0.1:{port}/healthz", timeout=1.0) is None


def test_up_stops_everything_when_one_service_dies(up: UpProcess):
    up.wait_for_line("all services healthy")
    children = children_of(up.process.pid)
    trainer = next(pid for pid in children if "trainer" in Path(f"/proc/{pid}/cmdline").read_text())
    os.kill(trainer, signal.SIGKILL)
    assert up.process.wait(timeout=60) != 0
    assert any("trainer exited" in line for line in up.lines)
    assert not any(alive(pid) for pid in children)
