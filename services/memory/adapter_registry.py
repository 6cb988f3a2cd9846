"""The adapter registry: PEFT adapter files on disk, their metadata in SQLite, the active one persisted.

Files are written to a temporary directory, fsynced and renamed into place before the metadata row is
committed, so a listed adapter always has complete files; a directory left without a row by a crash
is removed at start-up.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import shutil
import struct
import threading
import time
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from sqlalchemy import Connection, Engine, delete, insert, select, update

from expres.schemas.jobs import (
    ADAPTER_FILE_NAME_PATTERN,
    ALLOWED_ADAPTER_FILES,
    REQUIRED_ADAPTER_FILES,
    ActiveAdapter,
    Adapter,
    AdapterFile,
    AdapterMetadata,
)
from expres.services.common.exceptions import ConflictError, InvalidInputError, NotFoundError
from expres.services.memory.db import ADAPTER_LOCK, adapters, is_postgresql, lock_transaction, store_meta

MAX_ADAPTER_FILES = 16
_ACTIVE_KEY = "active_adapter"
_FILE_NAME = re.compile(ADAPTER_FILE_NAME_PATTERN)


def _utc(timestamp: float) -> datetime:
    return datetime.fromtimestamp(timestamp, tz=timezone.utc)


def _active_id(active: dict[str, Any] | None) -> str | None:
    return None if active is None else str(active["id"])


def validate_adapter_files(files: Mapping[str, bytes]) -> None:
    """PEFT format: both required files, a JSON object config, a well-formed safetensors header."""
    if len(files) > MAX_ADAPTER_FILES:
        raise InvalidInputError("files", f"at most {MAX_ADAPTER_FILES} files, got {len(files)}")
    for name in files:
        if not _FILE_NAME.match(name):
            raise InvalidInputError(f"files.{name}", "file names are plain names (letters, digits, . _ -)")
        if name not in ALLOWED_ADAPTER_FILES:
            raise InvalidInputError(
                f"files.{name}", f"not an adapter file: an adapter holds only {list(ALLOWED_ADAPTER_FILES)}"
            )
    for required in REQUIRED_ADAPTER_FILES:
        if required not in files:
            raise InvalidInputError(
                f"files.{required}", f"missing; a PEFT adapter needs {list(REQUIRED_ADAPTER_FILES)}"
            )
    try:
        config = json.loads(files["adapter_config.json"])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidInputError("files.adapter_config.json", f"not valid JSON ({exc})") from exc
    if not isinstance(config, dict):
        raise InvalidInputError("files.adapter_config.json", "expected a JSON object")
    _check_safetensors(files["adapter_model.safetensors"])
    if "expres_adapter.json" in files:
        try:
            if not isinstance(json.loads(files["expres_adapter.json"]), dict):
                raise ValueError("not an object")
        except (UnicodeDecodeError, ValueError) as exc:
            raise InvalidInputError("files.expres_adapter.json", f"expected a JSON object ({exc})") from exc
    if "README.md" in files:
        try:
            files["README.md"].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InvalidInputError("files.README.md", "expected UTF-8 text") from exc


def _check_safetensors(content: bytes) -> None:
    field = "files.adapter_model.safetensors"
    if len(content) < 8:
        raise InvalidInputError(field, "too short to be a safetensors file")
    (header_length,) = struct.unpack("<Q", content[:8])
    if header_length > len(content) - 8:
        raise InvalidInputError(field, "header length points past the end of the file (truncated?)")
    try:
        header = json.loads(content[8 : 8 + header_length])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidInputError(field, "header is not JSON: not a safetensors file") from exc
    if not isinstance(header, dict):
        raise InvalidInputError(field, "header is not a JSON object: not a safetensors file")


def _fsync_directory(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


# An uncommitted adapter directory younger than this may be another replica's upload in flight.
ORPHAN_AGE_S = 600.0


class AdapterRegistry:
    def __init__(self, engine: Engine, root: Path) -> None:
        self.engine = engine
        self.root = root
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._remove_orphans()

    def _remove_orphans(self) -> None:
        """Directories of uploads that never committed (a crash between the files and the row). With
        replicas sharing the directory, another one's upload may be in flight: only old ones go."""
        with self.engine.connect() as connection:
            known = set(connection.execute(select(adapters.c.id)).scalars())
        # One process owns a SQLite store's directory: there every uncommitted directory is an orphan.
        cutoff = time.time() - (ORPHAN_AGE_S if is_postgresql(self.engine) else 0.0)
        for entry in self.root.iterdir():
            if entry.is_dir() and entry.name not in known and entry.stat().st_mtime < cutoff:
                shutil.rmtree(entry, ignore_errors=True)

    def _adapter(self, row: Any, active_id: str | None) -> Adapter:
        metadata = AdapterMetadata.model_validate_json(row.metadata)
        files = [AdapterFile(**entry) for entry in json.loads(row.files)]
        return Adapter(
            **metadata.model_dump(),
            id=row.id,
            created_at=_utc(row.created_at),
            files=files,
            active=row.id == active_id,
        )

    @staticmethod
    def _active(connection: Connection) -> dict[str, Any] | None:
        value = connection.execute(select(store_meta.c.value).where(store_meta.c.key == _ACTIVE_KEY)).scalar()
        return None if value is None else json.loads(value)

    def _row(self, connection: Connection, adapter_id: str) -> Any:
        row = connection.execute(select(adapters).where(adapters.c.id == adapter_id)).one_or_none()
        if row is None:
            raise NotFoundError(f"adapter {adapter_id!r} not found")
        return row

    def create(self, metadata: AdapterMetadata, files: Mapping[str, bytes]) -> Adapter:
        """Stores an adapter; a job publishes at most one (a re-run job gets a 409 naming the first)."""
        validate_adapter_files(files)
        with self._lock:
            if metadata.job_id is not None:
                self._refuse_second_adapter_of(metadata.job_id)
            adapter_id = secrets.token_hex(8)
            staging = self.root / f".staging-{adapter_id}"
            staging.mkdir()
            entries = []
            for name, content in sorted(files.items()):
                with open(staging / name, "wb") as handle:
                    handle.write(content)
                    handle.flush()
                    os.fsync(handle.fileno())
                entries.append(
                    {"name": name, "size_bytes": len(content), "sha256": hashlib.sha256(content).hexdigest()}
                )
            _fsync_directory(staging)
            os.replace(staging, self.root / adapter_id)
            _fsync_directory(self.root)
            with self.engine.begin() as connection:
                lock_transaction(connection, ADAPTER_LOCK)
                if metadata.job_id is not None:
                    try:  # again, under the lock: another replica may have published it meanwhile
                        self._refuse_second_adapter_of(metadata.job_id, connection)
                    except ConflictError:
                        shutil.rmtree(self.root / adapter_id, ignore_errors=True)
                        raise
                connection.execute(
                    insert(adapters).values(
                        id=adapter_id,
                        metadata=metadata.model_dump_json(),
                        files=json.dumps(entries),
                        created_at=time.time(),
                    )
                )
                active = self._active(connection)
                return self._adapter(self._row(connection, adapter_id), _active_id(active))

    def of_job(self, job_id: str, connection: Connection | None = None) -> Adapter | None:
        return next((adapter for adapter in self.list(connection) if adapter.job_id == job_id), None)

    def _refuse_second_adapter_of(self, job_id: str, connection: Connection | None = None) -> None:
        existing = self.of_job(job_id, connection)
        if existing is not None:
            raise ConflictError(f"job {job_id} already published adapter {existing.id}")

    def list(self, connection: Connection | None = None) -> list[Adapter]:
        """Newest first."""
        if connection is None:
            with self.engine.connect() as fresh:
                return self.list(fresh)
        active = self._active(connection)
        rows = connection.execute(select(adapters).order_by(adapters.c.created_at.desc(), adapters.c.id))
        return [self._adapter(row, _active_id(active)) for row in rows]

    def get(self, adapter_id: str) -> Adapter:
        with self.engine.connect() as connection:
            active = self._active(connection)
            return self._adapter(self._row(connection, adapter_id), _active_id(active))

    def file_path(self, adapter_id: str, name: str) -> Path:
        adapter = self.get(adapter_id)
        if name not in {entry.name for entry in adapter.files}:
            raise NotFoundError(f"adapter {adapter_id} has no file {name!r}")
        return self.root / adapter_id / name

    def delete(self, adapter_id: str) -> None:
        with self._lock, self.engine.begin() as connection:
            lock_transaction(connection, ADAPTER_LOCK)
            self._row(connection, adapter_id)
            active = self._active(connection)
            if active is not None and active["id"] == adapter_id:
                raise ConflictError(f"adapter {adapter_id} is active; deactivate it before deleting it")
            connection.execute(delete(adapters).where(adapters.c.id == adapter_id))
        shutil.rmtree(self.root / adapter_id, ignore_errors=True)

    def active(self) -> ActiveAdapter:
        with self.engine.connect() as connection:
            active = self._active(connection)
            if active is None:
                return ActiveAdapter(adapter=None, activated_at=None)
            adapter = self._adapter(self._row(connection, active["id"]), active["id"])
            return ActiveAdapter(adapter=adapter, activated_at=_utc(active["activated_at"]))

    def _set_active(self, value: dict[str, Any] | None) -> None:
        """Sets (or clears) the active adapter; the adapter must exist in the same transaction, so a
        replica deleting it concurrently cannot leave the registry pointing at nothing."""
        with self.engine.begin() as connection:
            lock_transaction(connection, ADAPTER_LOCK)
            if value is not None:
                self._row(connection, value["id"])
            exists = connection.execute(
                select(store_meta.c.key).where(store_meta.c.key == _ACTIVE_KEY)
            ).scalar()
            if value is None:
                connection.execute(delete(store_meta).where(store_meta.c.key == _ACTIVE_KEY))
            elif exists is None:
                connection.execute(insert(store_meta).values(key=_ACTIVE_KEY, value=json.dumps(value)))
            else:
                connection.execute(
                    update(store_meta).where(store_meta.c.key == _ACTIVE_KEY).values(value=json.dumps(value))
                )

    def activate(self, adapter_id: str) -> ActiveAdapter:
        with self._lock:
            self._set_active({"id": adapter_id, "activated_at": time.time()})
        return self.active()

    def deactivate(self) -> ActiveAdapter:
        with self._lock:
            self._set_active(None)
        return self.active()
