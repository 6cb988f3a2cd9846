"""Services as child processes on free loopback ports: what the benchmarks and the integration tests
start (`expres up` is the user-facing equivalent, with fixed ports and log prefixes).

Each child runs `python -m clients.cli serve NAME --port P` in its own process group with its log in
a file; `kill()` is SIGKILL (a crash), `stop()` is SIGTERM then SIGKILL after a grace period.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

from clients.up import http_status


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@dataclass
class ServiceProcess:
    name: str
    env: dict[str, str]
    log_dir: Path
    port: int = field(default_factory=free_port)
    process: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def log_path(self) -> Path:
        return self.log_dir / f"{self.name}-{self.port}.log"

    def start(self, wait_for: str = "/healthz", timeout_s: float = 180.0) -> ServiceProcess:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        command = [
            sys.executable,
            "-m",
            "clients.cli",
            "serve",
            self.name,
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
        ]
        with open(self.log_path, "ab") as log:
            self.process = subprocess.Popen(
                command,
                env={**os.environ, **self.env},
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        deadline = time.monotonic() + timeout_s
        while http_status(self.url + wait_for, timeout=1.0) != 200:
            if self.process.poll() is not None:
                raise RuntimeError(
                    f"{self.name} exited with {self.process.returncode} during start-up:\n{self.tail()}"
                )
            if time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(
                    f"{self.name} not answering 200 on {wait_for} after {timeout_s:.0f} s:\n{self.tail()}"
                )
            time.sleep(0.2)
        return self

    def kill(self) -> None:
        """SIGKILL the whole process group: no shutdown handler runs (a crash, a power cut)."""
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()

    def stop(self, grace_s: float = 15.0) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        os.killpg(self.process.pid, signal.SIGTERM)
        try:
            self.process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            self.kill()

    def tail(self, lines: int = 40) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except FileNotFoundError:
            return "(no log)"


class LocalStack:
    """Memory, inference and trainer children sharing one data directory and settings."""

    def __init__(self, root: Path, env: dict[str, str] | None = None) -> None:
        self.root = root
        self.env = {
            "HF_HUB_OFFLINE": "1",
            "TRANSFORMERS_OFFLINE": "1",
            "EXPRES_DATA_DIR": str(root / "data"),
            **(env or {}),
        }
        self.memory = ServiceProcess("memory", dict(self.env), root / "logs")
        self.env["EXPRES_MEMORY_URL"] = self.memory.url
        self.children: list[ServiceProcess] = [self.memory]

    def service(self, name: str, **env: str) -> ServiceProcess:
        child = ServiceProcess(name, {**self.env, **env}, self.root / "logs")
        self.children.append(child)
        return child

    def close(self) -> None:
        for child in reversed(self.children):
            child.stop()

    def __enter__(self) -> LocalStack:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
