"""A private, throw-away PostgreSQL cluster: the database of the tests and of `expres bench fleet`.

`initdb` in a temporary directory, one server on a free loopback port (trust authentication, so
loopback only), stopped and deleted on exit: nothing needs to be running beforehand and nothing is
left behind. PostgreSQL refuses to run as root, so as root the binaries run as the `postgres` user
(`runuser`), which owns the directory. The binaries come from `EXPRES_PG_BINDIR`, else
`pg_config --bindir`, else the newest `/usr/lib/postgresql/*/bin` (Debian's layout).

Standard library only, like clients/src/expres/clients/supervisor.py (whose free-port helper it uses).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from types import TracebackType

from expres.clients.supervisor import LOOPBACK, free_port


class PostgresUnavailable(RuntimeError):
    """No PostgreSQL server binaries on this machine (or they cannot be run)."""


def find_bindir() -> Path | None:
    """The directory holding `initdb`, `pg_ctl` and `postgres`, or None when there is none."""
    configured = os.environ.get("EXPRES_PG_BINDIR")
    if configured:
        return Path(configured) if (Path(configured) / "initdb").exists() else None
    pg_config = shutil.which("pg_config")
    if pg_config:
        found = subprocess.run([pg_config, "--bindir"], capture_output=True, text=True, check=False)
        candidate = Path(found.stdout.strip())
        if found.returncode == 0 and (candidate / "initdb").exists():
            return candidate
    versions = (
        sorted(
            Path("/usr/lib/postgresql").glob("*/bin/initdb"),
            key=lambda path: int(path.parts[-3]),
            reverse=True,
        )
        if Path("/usr/lib/postgresql").is_dir()
        else []
    )
    return versions[0].parent if versions else None


class PostgresCluster:
    """`with PostgresCluster() as cluster: cluster.create_database("t")` -> a SQLAlchemy URL.

    `durable=False` (tests) turns off fsync: the cluster dies with the test session anyway, and the
    crash tests kill our services, never PostgreSQL."""

    def __init__(self, durable: bool = True, user: str = "postgres") -> None:
        self.durable = durable
        self.user = user
        self.port = 0
        self.root: Path | None = None
        self._bindir: Path | None = None
        self._as_user: list[str] = []

    # ---- lifecycle -----------------------------------------------------------------------------

    def start(self) -> PostgresCluster:
        bindir = find_bindir()
        if bindir is None:
            raise PostgresUnavailable(
                "no PostgreSQL server binaries (initdb, pg_ctl): install Debian's postgresql package or "
                "set EXPRES_PG_BINDIR"
            )
        self._bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="expres-pg-"))
        if os.geteuid() == 0:
            runuser = shutil.which("runuser")
            if runuser is None:
                raise PostgresUnavailable("running as root, and no `runuser` to run PostgreSQL as postgres")
            shutil.chown(self.root, user=self.user)
            self._as_user = [runuser, "-u", self.user, "--"]
        self.port = free_port()
        initdb = [
            str(bindir / "initdb"),
            "-D",
            str(self.data_dir),
            "-U",
            "postgres",
            "-A",
            "trust",
            "-E",
            "UTF8",
        ]
        if not self.durable:
            initdb.append("--no-sync")
        self._run(initdb)
        options = f"-p {self.port} -k {self.root} -c listen_addresses={LOOPBACK} -c max_connections=200"
        if not self.durable:
            options += " -c fsync=off -c synchronous_commit=off -c full_page_writes=off"
        self._run(
            [
                str(bindir / "pg_ctl"),
                "-D",
                str(self.data_dir),
                "-l",
                str(self.log_path),
                "-o",
                options,
                "-w",
                "-t",
                "60",
                "start",
            ]
        )
        return self

    def stop(self) -> None:
        if self.root is None or self._bindir is None:
            return
        if (self.data_dir / "postmaster.pid").exists():
            self._run(
                [str(self._bindir / "pg_ctl"), "-D", str(self.data_dir), "-m", "fast", "-w", "stop"],
                check=False,
            )
        shutil.rmtree(self.root, ignore_errors=True)
        self.root = None

    def __enter__(self) -> PostgresCluster:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # ---- databases -----------------------------------------------------------------------------

    @property
    def data_dir(self) -> Path:
        assert self.root is not None, "the cluster is not started"
        return self.root / "data"

    @property
    def log_path(self) -> Path:
        assert self.root is not None, "the cluster is not started"
        return self.root / "server.log"

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://postgres@{LOOPBACK}:{self.port}/{database}"

    def create_database(self, name: str) -> str:
        """A new empty database; returns its SQLAlchemy URL."""
        assert self._bindir is not None, "the cluster is not started"
        self._run(
            [str(self._bindir / "createdb"), "-h", LOOPBACK, "-p", str(self.port), "-U", "postgres", name]
        )
        return self.url(name)

    def _run(self, command: list[str], check: bool = True) -> None:
        result = subprocess.run([*self._as_user, *command], capture_output=True, text=True, check=False)
        if check and result.returncode != 0:
            log = self.log_path.read_text(errors="replace")[-2000:] if self.log_path.exists() else ""
            raise PostgresUnavailable(
                f"{Path(command[0]).name} failed ({result.returncode}): {result.stderr.strip()[-2000:]}\n{log}"
            )
