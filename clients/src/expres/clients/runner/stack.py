"""The services an experiment talks to: the running ones, or a stack started for the run and stopped after.

A stack started here (`expres.clients.supervisor.Supervisor`, the same one `expres up` runs) keeps its state under the run's
state directory, serves on the requested ports (free ones when those are taken), never adapts on its
own (`EXPRES_AUTO_ADAPT=false`: the runner decides every adaptation) and has buffers large enough that
nothing the run stores is evicted, so that deleting a seed's episodes returns the memory to what it was.
"""

from __future__ import annotations

import json
import secrets
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Literal
from urllib.parse import urlparse

from expres.clients.supervisor import SERVICE_ORDER, ServiceProcess, Supervisor, free_port, is_healthy
from expres.schemas import defaults

StartMode = Literal["auto", "never", "always"]
RUN_BUFFER_CAPACITY = 20_000  # per buffer; the full preset stores a few thousand experiences at most
QUIET_LOG_LEVEL = "WARNING"  # the children share the terminal with the progress bars


@dataclass(frozen=True)
class Endpoints:
    inference_url: str
    memory_url: str
    owned: bool  # started by this run (and stopped after it)
    api_key: str | None = None  # the run's own operator key, on a stack it started (keys with roles)


class ServiceError(RuntimeError):
    pass


class RunStack:
    """`with RunStack(...) as endpoints:` the services for the run."""

    def __init__(
        self,
        inference_url: str,
        memory_url: str,
        state_dir: Path,
        start: StartMode = "auto",
        trainer_port: int = defaults.TRAINER_PORT,
        startup_timeout_s: float = 180.0,
        extra_env: dict[str, str] | None = None,
        log_path: Path | None = None,
    ) -> None:
        if start not in ("auto", "never", "always"):
            raise ValueError(f"start must be auto, never or always, got {start!r}")
        self.inference_url = inference_url.rstrip("/")
        self.memory_url = memory_url.rstrip("/")
        self.state_dir = state_dir
        self.start = start
        self.trainer_port = trainer_port
        self.startup_timeout_s = startup_timeout_s
        self.extra_env = dict(extra_env or {})
        self.log_path = log_path
        self._stack: Supervisor | None = None
        self._thread: threading.Thread | None = None
        self.startup_s: float = 0.0

    def __enter__(self) -> Endpoints:
        running = is_healthy(self.inference_url) and is_healthy(self.memory_url)
        if running and self.start != "always":
            return Endpoints(self.inference_url, self.memory_url, owned=False)
        if self.start == "never":
            raise ServiceError(
                f"no healthy services at {self.inference_url} and {self.memory_url}; start them with "
                "`expres up`, or let the experiment start its own (--services auto)"
            )
        return self._launch()

    def _launch(self) -> Endpoints:
        started = time.monotonic()
        host = urlparse(self.inference_url).hostname or defaults.HOST
        wanted = {
            "inference": urlparse(self.inference_url).port or defaults.INFERENCE_PORT,
            "memory": urlparse(self.memory_url).port or defaults.MEMORY_PORT,
            "trainer": self.trainer_port,
        }
        ports = {name: free_port(host, wanted[name]) for name in SERVICE_ORDER}
        self.state_dir.mkdir(parents=True, exist_ok=True)
        env: dict[str, str] = {}
        env.update(
            {
                "EXPRES_DATA_DIR": str(self.state_dir),
                "EXPRES_MEMORY_URL": defaults.local_url(ports["memory"], host),
                "EXPRES_AUTO_ADAPT": "false",
                "EXPRES_SUCCESS_CAPACITY": str(RUN_BUFFER_CAPACITY),
                "EXPRES_FAILURE_CAPACITY": str(RUN_BUFFER_CAPACITY),
                "EXPRES_LOG_LEVEL": QUIET_LOG_LEVEL,
            }
        )
        env.update(self.extra_env)
        per_service: dict[str, dict[str, str]] = {name: {} for name in SERVICE_ORDER}
        admin_key = env.get("EXPRES_API_KEY")
        if admin_key is None:
            # Keys with roles, as a fleet runs them: a service key each for the inference service and the
            # trainer, and an operator key for this run (made below), so that the memory's audit trail
            # names who activated what.
            admin_key = secrets.token_urlsafe(32)
            service_keys = {name: secrets.token_urlsafe(32) for name in ("inference", "trainer")}
            env.update({"EXPRES_API_KEY": admin_key, "EXPRES_AUTH_KEYS": "true"})
            per_service["memory"]["EXPRES_SERVICE_KEYS"] = json.dumps(service_keys)
            for name, key in service_keys.items():
                per_service[name]["EXPRES_MEMORY_API_KEY"] = key
        services = [
            ServiceProcess(name, {**env, **per_service[name]}, host=host, port=ports[name])
            for name in SERVICE_ORDER
        ]
        by_name = {s.name: s for s in services}
        self._stack = Supervisor(services, self.startup_timeout_s)
        self._thread = threading.Thread(target=self._stack.run, name="expres-stack", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.startup_timeout_s * len(services)
        try:
            while not all(is_healthy(s.url) for s in services):
                if not self._thread.is_alive() or time.monotonic() > deadline:
                    raise ServiceError("the services did not all become healthy; see their output above")
                time.sleep(0.5)
            memory_url = by_name["memory"].url
            run_key = self._operator_key(memory_url, admin_key) if "EXPRES_AUTH_KEYS" in env else None
        except BaseException:  # a failed start or an interrupt here: `with` calls no __exit__ for us
            self._shutdown()
            raise
        self.startup_s = time.monotonic() - started
        print(
            f"[experiment] services started in {self.startup_s:.1f} s: "
            + ", ".join(f"{s.name} {s.url}" for s in services),
            file=sys.stderr,
            flush=True,
        )
        return Endpoints(by_name["inference"].url, by_name["memory"].url, owned=True, api_key=run_key)

    @staticmethod
    def _operator_key(memory_url: str, admin_key: str) -> str:
        """A new operator key for this invocation (a resumed run makes its own: keys are shown once)."""
        from expres.clients.sdk import MemoryClient

        with MemoryClient(memory_url, api_key=admin_key) as admin:
            return admin.create_key(f"experiment-runner-{int(time.time())}", "operator").key

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._shutdown()

    def _shutdown(self) -> None:
        if self._stack is None:
            return
        self._stack.request_stop()
        if self._thread is not None:
            self._thread.join(timeout=30)
        self._stack.stop_all()
        self._stack = None

    def alive(self) -> bool:
        """False once a service of a stack started here has exited."""
        return self._thread is None or self._thread.is_alive()
