"""Services as supervised child processes: the one home of starting, health-checking and stopping them.

Each service runs as `python -m expres.clients.cli serve NAME --host H --port P` in its own process group, so
stopping it stops whatever it spawned. Two users:
- `Supervisor`: the whole stack in order, each healthy before the next starts, watched until one dies
  or a stop is requested, then stopped together (`expres up`, the experiment's own stack). A
  half-running stack answers requests wrongly rather than not at all, hence "stop together".
- `LocalStack`: memory, inference and trainer children on free loopback ports sharing one data
  directory, each logging to a file (benchmarks and integration tests); `kill()` is a crash (SIGKILL),
  `stop()` a shutdown (SIGTERM, then SIGKILL after a grace period).

Standard library only: a robot that installed the client extra can run it.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO

from expres.schemas import defaults

SERVICE_ORDER = ("memory", "inference", "trainer")
LOOPBACK = defaults.HOST


def free_port(host: str = LOOPBACK, preferred: int | None = None) -> int:
    """`preferred` when nothing listens there, else a free port the OS picks."""
    if preferred is not None:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((host, preferred))
                return preferred
            except OSError:
                pass
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Inside: SIGTERM raises KeyboardInterrupt in the main thread, so a `with` that owns children
    (services started with their own session, which outlive their parent) stops them on the way out,
    as Ctrl-C does. Without it a `kill` of the parent leaves its services holding their ports."""

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    if threading.current_thread() is not threading.main_thread():  # signal handlers are main-thread only
        yield
        return
    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def http_status(url: str, timeout: float = 2.0) -> int | None:
    """The status a GET of `url` answers, or None when nothing answers."""
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            return int(response.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)
    except (urllib.error.URLError, ConnectionError, TimeoutError, OSError):
        return None


def is_healthy(base_url: str, timeout: float = 1.0) -> bool:
    return http_status(f"{base_url}/healthz", timeout=timeout) == 200


@dataclass
class ServiceProcess:
    """One service child. `log_path` None: its output goes to stdout, each line prefixed by its name."""

    name: str
    env: dict[str, str] = field(default_factory=dict)  # on top of this process's environment
    log_path: Path | None = None
    host: str = LOOPBACK
    port: int = 0  # 0: a free port, picked now
    process: subprocess.Popen[bytes] | None = field(default=None, repr=False)
    _log_thread: threading.Thread | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.port == 0:
            self.port = free_port(self.host)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def command(self) -> list[str]:
        """What the child runs: `expres serve NAME` on this host and port."""
        command = [sys.executable, "-m", "expres.clients.cli", "serve", self.name]
        return command + ["--host", self.host, "--port", str(self.port)]

    def spawn(self) -> ServiceProcess:
        """Starts the child and returns at once; `wait_healthy` or `start` waits for it."""
        command = self.command()
        env = {**os.environ, **self.env}
        if self.log_path is None:
            self.process = subprocess.Popen(
                command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
            )
            self._log_thread = threading.Thread(target=self._stream_with_prefix, daemon=True)
            self._log_thread.start()
        else:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.log_path, "ab") as log:
                self.process = subprocess.Popen(
                    command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
                )
        return self

    def wait_healthy(
        self, timeout_s: float, path: str = "/healthz", stop: threading.Event | None = None
    ) -> str | None:
        """None once `path` answers 200; otherwise why not (the child exited, the time ran out, or
        `stop` was set)."""
        assert self.process is not None, "spawn() first"
        deadline = time.monotonic() + timeout_s
        while http_status(self.url + path, timeout=1.0) != 200:
            if self.process.poll() is not None:
                return f"{self.name} exited during start-up (code {self.process.returncode})"
            if stop is not None and stop.is_set():
                return "stop requested"
            if time.monotonic() > deadline:
                return f"{self.name} not answering 200 on {path} after {timeout_s:.0f} s"
            time.sleep(0.2)
        return None

    def start(self, wait_for: str = "/healthz", timeout_s: float = 180.0) -> ServiceProcess:
        """Spawns the child and waits until `wait_for` answers 200; RuntimeError (with the log's tail)
        when it exits or times out first."""
        self.spawn()
        problem = self.wait_healthy(timeout_s, wait_for)
        if problem is not None:
            self.kill()
            raise RuntimeError(f"{problem}:\n{self.tail()}")
        return self

    def restart(self, wait_for: str = "/healthz", timeout_s: float = 180.0) -> ServiceProcess:
        """A new child on the same port and settings (after a crash or a shutdown), healthy on return."""
        self.kill()
        return self.start(wait_for, timeout_s)

    def poll(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def terminate(self) -> None:
        """SIGTERM to the whole process group (a shutdown: handlers run); returns at once."""
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)

    def kill(self) -> None:
        """SIGKILL the whole process group: no shutdown handler runs (a crash, a power cut)."""
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()

    def stop(self, grace_s: float = 15.0) -> None:
        self.terminate()
        self.wait_stopped(grace_s)

    def wait_stopped(self, grace_s: float) -> None:
        """Waits `grace_s` for the child to exit, then kills it."""
        if self.process is None:
            return
        try:
            self.process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            self.kill()

    def tail(self, lines: int = 40) -> str:
        if self.log_path is None:
            return "(output went to the terminal)"
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except FileNotFoundError:
            return "(no log)"

    def _stream_with_prefix(self) -> None:
        assert self.process is not None and self.process.stdout is not None
        out: IO[str] = sys.stdout
        prefix = f"{self.name:9s}| "
        for raw in iter(self.process.stdout.readline, b""):
            out.write(prefix + raw.decode(errors="replace"))
            out.flush()


class Supervisor:
    """Starts services in order (each healthy before the next), watches them, stops them together."""

    def __init__(self, services: list[ServiceProcess], startup_timeout_s: float) -> None:
        self.services = services
        self.startup_timeout_s = startup_timeout_s
        self._stop = threading.Event()

    def request_stop(self) -> None:
        self._stop.set()

    def run(self) -> int:
        """Until a stop is requested (0) or a service fails to start or exits (its code, at least 1)."""
        for service in self.services:
            service.spawn()
            problem = service.wait_healthy(self.startup_timeout_s, stop=self._stop)
            if problem is not None:
                if not self._stop.is_set():
                    print(f"[up] {problem}", flush=True)
                return 1
            print(f"[up] {service.name:9s} healthy at {service.url}", flush=True)
        print("[up] all services healthy; Ctrl-C stops them", flush=True)
        while not self._stop.wait(0.5):
            for service in self.services:
                code = service.poll()
                if code is not None:
                    print(f"[up] {service.name} exited with code {code}; stopping the others", flush=True)
                    return code or 1
        print("[up] stopping", flush=True)
        return 0

    def stop_all(self, grace_s: float = 15.0) -> None:
        """SIGTERM to every child (last started first), then wait for each, killing the stragglers."""
        for service in reversed(self.services):
            service.terminate()
        for service in self.services:
            service.wait_stopped(grace_s)


class LocalStack:
    """Memory, inference and trainer children on free loopback ports sharing one data directory and
    settings, each logging to `root/logs`; `service(name)` adds an unstarted child."""

    def __init__(self, root: Path, env: dict[str, str] | None = None) -> None:
        self.root = root
        self.env = {
            "HF_HUB_OFFLINE": "1",
            "TRANSFORMERS_OFFLINE": "1",
            "EXPRES_DATA_DIR": str(root / "data"),
            **(env or {}),
        }
        self.memory = self._child("memory", dict(self.env))
        self.env["EXPRES_MEMORY_URL"] = self.memory.url
        self.children: list[ServiceProcess] = [self.memory]

    def _child(self, name: str, env: dict[str, str]) -> ServiceProcess:
        child = ServiceProcess(name, env)
        child.log_path = self.root / "logs" / f"{name}-{child.port}.log"
        return child

    def service(self, name: str, **env: str) -> ServiceProcess:
        child = self._child(name, {**self.env, **env})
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
