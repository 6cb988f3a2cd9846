"""`expres up`: the whole stack as child processes, healthy before it says so, stopped together.

Each service runs as `expres serve NAME` in its own process so a crash in one is visible and the
others are stopped with it (a half-running stack answers requests wrongly rather than not at all).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

SERVICE_ORDER = ("memory", "inference", "trainer")
DEFAULT_PORTS = {"memory": 8001, "inference": 8000, "trainer": 8002}


@dataclass
class ChildService:
    name: str
    port: int
    host: str
    process: subprocess.Popen[bytes] | None = None
    log_thread: threading.Thread | None = field(default=None, repr=False)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"


def register(cli) -> None:
    parser = cli.command(
        "up", "start memory, inference and trainer; stop all on Ctrl-C or when one dies", run_up
    )
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--memory-port", type=int, default=DEFAULT_PORTS["memory"])
    parser.add_argument("--inference-port", type=int, default=DEFAULT_PORTS["inference"])
    parser.add_argument("--trainer-port", type=int, default=DEFAULT_PORTS["trainer"])
    parser.add_argument("--data-dir", type=Path, default=None, help="memory data directory (EXPRES_DATA_DIR)")
    parser.add_argument(
        "--checkpoint", type=Path, default=None, help="base checkpoint (default: the shipped one)"
    )
    parser.add_argument(
        "--startup-timeout", type=float, default=120.0, help="seconds to wait for each /healthz"
    )


def run_up(args: argparse.Namespace) -> int:
    ports = {"memory": args.memory_port, "inference": args.inference_port, "trainer": args.trainer_port}
    services = [ChildService(name, ports[name], args.host) for name in SERVICE_ORDER]
    env = dict(os.environ)
    env["EXPRES_MEMORY_URL"] = services[0].url
    if args.data_dir is not None:
        env["EXPRES_DATA_DIR"] = str(args.data_dir)
    if args.checkpoint is not None:
        env["EXPRES_CHECKPOINT"] = str(args.checkpoint)
    stack = Stack(services, env, args.startup_timeout)
    # Both signals stop the stack, also where a shell started `expres up` with SIGINT ignored.
    previous = {
        sig: signal.signal(sig, lambda *_: stack.request_stop()) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        return stack.run()
    finally:
        stack.stop_all()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class Stack:
    def __init__(self, services: list[ChildService], env: dict[str, str], startup_timeout: float) -> None:
        self.services = services
        self.env = env
        self.startup_timeout = startup_timeout
        self._stop = threading.Event()

    def request_stop(self) -> None:
        self._stop.set()

    def run(self) -> int:
        for service in self.services:
            self._start(service)
            if not self._wait_healthy(service):
                return 1
            print(f"[up] {service.name:9s} healthy at {service.url}", flush=True)
        print("[up] all services healthy; Ctrl-C stops them", flush=True)
        while not self._stop.wait(0.5):
            for service in self.services:
                assert service.process is not None
                code = service.process.poll()
                if code is not None:
                    print(f"[up] {service.name} exited with code {code}; stopping the others", flush=True)
                    return code or 1
        print("[up] stopping", flush=True)
        return 0

    def _start(self, service: ChildService) -> None:
        command = [
            sys.executable,
            "-m",
            "clients.cli",
            "serve",
            service.name,
            "--host",
            service.host,
            "--port",
            str(service.port),
        ]
        service.process = subprocess.Popen(
            command, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
        )
        service.log_thread = threading.Thread(target=_stream_with_prefix, args=(service,), daemon=True)
        service.log_thread.start()

    def _wait_healthy(self, service: ChildService) -> bool:
        deadline = time.monotonic() + self.startup_timeout
        assert service.process is not None
        while time.monotonic() < deadline and not self._stop.is_set():
            if service.process.poll() is not None:
                print(
                    f"[up] {service.name} exited during start-up (code {service.process.returncode})",
                    flush=True,
                )
                return False
            if is_healthy(service.url):
                return True
            time.sleep(0.25)
        if not self._stop.is_set():
            print(f"[up] {service.name} not healthy after {self.startup_timeout:.0f} s", flush=True)
        return False

    def stop_all(self) -> None:
        for service in reversed(self.services):
            process = service.process
            if process is None or process.poll() is not None:
                continue
            os.killpg(process.pid, signal.SIGTERM)
        for service in self.services:
            if service.process is None:
                continue
            try:
                service.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(service.process.pid, signal.SIGKILL)
                service.process.wait()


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


def _stream_with_prefix(service: ChildService) -> None:
    assert service.process is not None and service.process.stdout is not None
    prefix = f"{service.name:9s}| "
    for raw in iter(service.process.stdout.readline, b""):
        sys.stdout.write(prefix + raw.decode(errors="replace"))
        sys.stdout.flush()
