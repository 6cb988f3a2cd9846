"""The adapter registry: PEFT adapter files on disk, their metadata in the database, and the per-site map
of what serves (each site's active adapter and its canary), persisted.

Files are written to a temporary directory, fsynced and renamed into place before the metadata row is
committed, so a listed adapter always has complete files; a directory left without a row by a crash
is removed at start-up. The site map is one JSON value read and written in one transaction under the
adapter lock, so replicas sharing a PostgreSQL database change it one at a time.
"""

from __future__ import annotations

import hashlib
import json
import logging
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

from expres.schemas.defaults import DEFAULT_SITE
from expres.schemas.jobs import (
    ADAPTER_ENCODER_FILE,
    ADAPTER_FILE_NAME_PATTERN,
    ALLOWED_ADAPTER_FILES,
    REQUIRED_ADAPTER_FILES,
    ActiveAdapter,
    Adapter,
    AdapterFile,
    AdapterMetadata,
    ArmCounts,
    Canary,
    CanaryDecision,
    CanaryOutcome,
    CanaryRule,
    SiteAdapters,
    SiteMap,
)
from expres.services.common.exceptions import ConflictError, InvalidInputError, NotFoundError
from expres.services.memory.canary import decide, probability_better
from expres.services.memory.db import (
    ADAPTER_LOCK,
    SITE_ADAPTERS_KEY,
    adapters,
    is_postgresql,
    lock_transaction,
    store_meta,
)

logger = logging.getLogger("expres.memory.adapters")

MAX_ADAPTER_FILES = 16
_FILE_NAME = re.compile(ADAPTER_FILE_NAME_PATTERN)
# A site's entry: {"id": active adapter or None, "activated_at", "canary": running canary or None,
# "last_canary": the last decided one}. A canary: {"candidate", "incumbent", "rule", "started_at",
# "arms": {"candidate": [successes, episodes], "incumbent": [...]}, "episodes": counted episode ids,
# "decision", "decided_at"}.
Sites = dict[str, dict[str, Any]]


def _utc(timestamp: float) -> datetime:
    return datetime.fromtimestamp(timestamp, tz=timezone.utc)


def _utc_or_none(timestamp: float | None) -> datetime | None:
    return None if timestamp is None else _utc(timestamp)


def _canary_view(canary: dict[str, Any]) -> Canary:
    arms = canary["arms"]
    return Canary(
        candidate=ArmCounts(
            adapter_id=canary["candidate"], episodes=arms["candidate"][1], successes=arms["candidate"][0]
        ),
        incumbent=ArmCounts(
            adapter_id=canary["incumbent"], episodes=arms["incumbent"][1], successes=arms["incumbent"][0]
        ),
        rule=CanaryRule(**canary["rule"]),
        started_at=_utc(canary["started_at"]),
        p_candidate_better=probability_better(tuple(arms["candidate"]), tuple(arms["incumbent"])),
        decision=canary["decision"],
        decided_at=_utc_or_none(canary.get("decided_at")),
    )


def validate_adapter_files(files: Mapping[str, bytes]) -> None:
    """PEFT format: both required files, a JSON object config, well-formed safetensors headers."""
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
    for weights in ("adapter_model.safetensors", ADAPTER_ENCODER_FILE):
        if weights in files:
            _check_safetensors(files[weights], f"files.{weights}")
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


def _check_safetensors(content: bytes, field: str) -> None:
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


def unknown_adapter(adapter_id: str) -> NotFoundError:
    """The 404 of an adapter id that names nothing, also what a caller is told of one it may not see."""
    return NotFoundError(f"adapter {adapter_id!r} not found")


class AdapterRegistry:
    def __init__(self, engine: Engine, root: Path, clock: Any = time.time) -> None:
        self.engine = engine
        self.root = root
        self.clock = clock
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

    def _adapter(self, row: Any, sites: Sites) -> Adapter:
        metadata = AdapterMetadata.model_validate_json(row.metadata)
        files = [AdapterFile(**entry) for entry in json.loads(row.files)]
        return Adapter(
            **metadata.model_dump(),
            id=row.id,
            created_at=_utc(row.created_at),
            files=files,
            active=any(entry.get("id") == row.id for entry in sites.values()),
            canary=any((entry.get("canary") or {}).get("candidate") == row.id for entry in sites.values()),
        )

    @staticmethod
    def _sites(connection: Connection) -> Sites:
        value = connection.execute(
            select(store_meta.c.value).where(store_meta.c.key == SITE_ADAPTERS_KEY)
        ).scalar()
        return {} if value is None else dict(json.loads(value))

    @staticmethod
    def _write_sites(connection: Connection, sites: Sites) -> None:
        # A site back to the base with no canary history says nothing: keep the map to what serves.
        kept = {
            site: entry
            for site, entry in sites.items()
            if entry.get("id") is not None or entry.get("canary") or entry.get("last_canary")
        }
        value = json.dumps(kept, sort_keys=True)
        exists = connection.execute(
            select(store_meta.c.key).where(store_meta.c.key == SITE_ADAPTERS_KEY)
        ).scalar()
        if exists is None:
            connection.execute(insert(store_meta).values(key=SITE_ADAPTERS_KEY, value=value))
        else:
            connection.execute(
                update(store_meta).where(store_meta.c.key == SITE_ADAPTERS_KEY).values(value=value)
            )

    def _row(self, connection: Connection, adapter_id: str) -> Any:
        row = connection.execute(select(adapters).where(adapters.c.id == adapter_id)).one_or_none()
        if row is None:
            raise unknown_adapter(adapter_id)
        return row

    def _site_of(self, connection: Connection, adapter_id: str) -> str:
        return AdapterMetadata.model_validate_json(self._row(connection, adapter_id).metadata).site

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
                return self._adapter(self._row(connection, adapter_id), self._sites(connection))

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
        sites = self._sites(connection)
        rows = connection.execute(select(adapters).order_by(adapters.c.created_at.desc(), adapters.c.id))
        return [self._adapter(row, sites) for row in rows]

    def get(self, adapter_id: str) -> Adapter:
        with self.engine.connect() as connection:
            return self._adapter(self._row(connection, adapter_id), self._sites(connection))

    def file_path(self, adapter_id: str, name: str) -> Path:
        adapter = self.get(adapter_id)
        if name not in {entry.name for entry in adapter.files}:
            raise NotFoundError(f"adapter {adapter_id} has no file {name!r}")
        return self.root / adapter_id / name

    def delete(self, adapter_id: str) -> None:
        with self._lock, self.engine.begin() as connection:
            lock_transaction(connection, ADAPTER_LOCK)
            self._row(connection, adapter_id)
            for site, entry in self._sites(connection).items():
                if entry.get("id") == adapter_id:
                    raise ConflictError(
                        f"adapter {adapter_id} is active at site {site!r}; deactivate it before deleting it"
                    )
                if (entry.get("canary") or {}).get("candidate") == adapter_id:
                    raise ConflictError(
                        f"adapter {adapter_id} is the canary of site {site!r}; roll it back before deleting it"
                    )
            connection.execute(delete(adapters).where(adapters.c.id == adapter_id))
        shutil.rmtree(self.root / adapter_id, ignore_errors=True)

    # --- what serves where -----------------------------------------------------------------------------
    def active(self, site: str = DEFAULT_SITE) -> ActiveAdapter:
        with self.engine.connect() as connection:
            entry = self._sites(connection).get(site) or {}
            adapter_id = entry.get("id")
            if adapter_id is None:
                return ActiveAdapter(adapter=None, activated_at=None, site=site)
            adapter = self._adapter(self._row(connection, adapter_id), self._sites(connection))
            return ActiveAdapter(adapter=adapter, activated_at=_utc(entry["activated_at"]), site=site)

    def site_map(self) -> SiteMap:
        with self.engine.connect() as connection:
            sites = self._sites(connection)
            out = []
            for site in sorted(sites):
                entry = sites[site]
                adapter_id = entry.get("id")
                out.append(
                    SiteAdapters(
                        site=site,
                        adapter=None
                        if adapter_id is None
                        else self._adapter(self._row(connection, adapter_id), sites),
                        activated_at=_utc_or_none(entry.get("activated_at")),
                        canary=_canary_view(entry["canary"]) if entry.get("canary") else None,
                        last_canary=_canary_view(entry["last_canary"]) if entry.get("last_canary") else None,
                    )
                )
            return SiteMap(sites=out)

    def _change(self, change: Any) -> Any:
        """Runs `change(connection, sites)` on the site map in one locked transaction and writes it back;
        the adapters it names must exist in that transaction (a replica deleting one concurrently cannot
        leave a site pointing at nothing)."""
        with self._lock, self.engine.begin() as connection:
            lock_transaction(connection, ADAPTER_LOCK)
            sites = self._sites(connection)
            result = change(connection, sites)
            self._write_sites(connection, sites)
            return result

    def _end_canary(self, entry: dict[str, Any], decision: CanaryDecision, now: float) -> None:
        canary = entry.get("canary")
        if canary is None:
            return
        canary = {**canary, "decision": decision, "decided_at": now}
        canary.pop("episodes", None)
        entry["canary"] = None
        entry["last_canary"] = canary
        if decision == "promoted":
            entry["id"], entry["activated_at"] = canary["candidate"], now
        logger.info(
            "canary decided",
            extra={
                "decision": decision,
                "candidate": canary["candidate"],
                "incumbent": canary["incumbent"],
                "arms": canary["arms"],
            },
        )

    def activate(self, adapter_id: str) -> ActiveAdapter:
        """Makes the adapter its site's active one at once (an operator's promotion); a canary running
        there ends: promoted if it was this adapter, stopped otherwise."""

        def change(connection: Connection, sites: Sites) -> str:
            site = self._site_of(connection, adapter_id)
            entry = sites.setdefault(site, {"id": None, "activated_at": None})
            now = self.clock()
            canary = entry.get("canary")
            if canary is not None:
                self._end_canary(entry, "promoted" if canary["candidate"] == adapter_id else "stopped", now)
            entry["id"], entry["activated_at"] = adapter_id, now
            return site

        return self.active(self._change(change))

    def deactivate(self, site: str | None = None) -> ActiveAdapter:
        """One site (None: every site) back to the base; canaries there stop."""

        def change(connection: Connection, sites: Sites) -> None:
            now = self.clock()
            for name, entry in sites.items():
                if site is None or name == site:
                    self._end_canary(entry, "stopped", now)
                    entry["id"], entry["activated_at"] = None, None

        self._change(change)
        return self.active(site or DEFAULT_SITE)

    def start_canary(self, adapter_id: str, rule: CanaryRule) -> SiteAdapters:
        """The adapter serves a share of its site's new episodes against the site's active adapter (or
        the base) until their outcomes decide; a canary already running there is stopped."""
        if rule.max_episodes < rule.min_episodes:
            raise InvalidInputError(
                "rule.max_episodes", f"must be >= min_episodes ({rule.min_episodes}), got {rule.max_episodes}"
            )

        def change(connection: Connection, sites: Sites) -> str:
            site = self._site_of(connection, adapter_id)
            entry = sites.setdefault(site, {"id": None, "activated_at": None})
            if entry.get("id") == adapter_id:
                raise ConflictError(f"adapter {adapter_id} is already the active adapter of site {site!r}")
            now = self.clock()
            self._end_canary(entry, "stopped", now)
            entry["canary"] = {
                "candidate": adapter_id,
                "incumbent": entry.get("id"),
                "rule": rule.model_dump(),
                "started_at": now,
                "arms": {"candidate": [0, 0], "incumbent": [0, 0]},
                "episodes": [],
                "decision": "running",
            }
            return site

        return self._site_entry(self._change(change))

    def record_outcome(self, outcome: CanaryOutcome) -> SiteAdapters:
        """Counts one episode's outcome for its site's canary (once per episode; an episode served by
        an adapter in neither arm is not counted) and applies the rule."""

        def change(connection: Connection, sites: Sites) -> None:
            entry = sites.get(outcome.site)
            canary = None if entry is None else entry.get("canary")
            if entry is None or canary is None or outcome.episode_id in canary["episodes"]:
                return
            if outcome.adapter_id == canary["candidate"]:
                arm = "candidate"
            elif outcome.adapter_id == canary["incumbent"]:
                arm = "incumbent"
            else:
                return
            successes, episodes = canary["arms"][arm]
            canary["arms"][arm] = [successes + int(outcome.success), episodes + 1]
            canary["episodes"].append(outcome.episode_id)
            decision = decide(
                CanaryRule(**canary["rule"]),
                tuple(canary["arms"]["candidate"]),
                tuple(canary["arms"]["incumbent"]),
            )
            if decision != "running":
                self._end_canary(entry, decision, self.clock())

        self._change(change)
        return self._site_entry(outcome.site)

    def decide_by_hand(self, site: str, decision: CanaryDecision) -> SiteAdapters:
        """An operator ends the site's canary: `promoted` or `rolled_back`."""

        def change(connection: Connection, sites: Sites) -> None:
            entry = sites.get(site)
            if entry is None or entry.get("canary") is None:
                raise NotFoundError(f"site {site!r} has no running canary")
            self._end_canary(entry, decision, self.clock())

        self._change(change)
        return self._site_entry(site)

    def _site_entry(self, site: str) -> SiteAdapters:
        return next(
            (entry for entry in self.site_map().sites if entry.site == site),
            SiteAdapters(site=site, adapter=None),
        )
