"""The experience store: database rows (source of truth), two FIFO buffers and their vector indexes.

Writes are serialised by one lock (FAISS/numpy indexes are not safe to mutate concurrently) and commit
before the indexes change; searches share a readers-writer lock and run concurrently. At start-up the
indexes are rebuilt from the database and checked against it.

On SQLite one process owns the file and applies its own writes to its indexes. On PostgreSQL several
replicas share the database: every write transaction first takes one advisory lock (so the FIFO
counts, the cycle counter and the episode checks see every other replica's committed writes) and
records the ids it touched in `experience_changes`; each replica, its own writes included, brings its
indexes up to date by reading that feed in `seq` order (`catch_up`), prompted by NOTIFY. What the
feed holds, how it is written and read, and the thread that listens: `expres.services.memory.replication`.

The tables are `expres.services.memory.db`'s, the indexes `expres.services.memory.index`'s and retrieval
`expres.services.memory.retrieval`'s; what stays here is one invariant, kept in one class on purpose:
rows commit before any index changes, under the write lock, and readers see the indexes whole. Frames
(`experience_frames`) are written and deleted with their experiences and read by `frames` alone.
"""

from __future__ import annotations

import base64
import logging
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import Connection, Integer, and_, delete, func, insert, make_url, select, text, update
from sqlalchemy.exc import SQLAlchemyError

from expres.schemas.common import SQLITE_INT_MAX, Page
from expres.schemas.memory import (
    RAW_IMAGE_BYTES,
    BufferName,
    BufferStats,
    EncoderFrame,
    Experience,
    ExperienceIn,
    FramesResponse,
    InsertExperiencesResponse,
    Placement,
    StatsResponse,
    StoredFrame,
)
from expres.services.common.encoding import decimal
from expres.services.common.exceptions import ConflictError, InvalidInputError, NotFoundError
from expres.services.common.rwlock import ReadWriteLock
from expres.services.memory.config import MemorySettings
from expres.services.memory.db import (
    ID_CHUNK,
    IN_MEMORY_URL,
    SUMMARY_COLUMNS,
    WRITE_LOCK,
    create_store_engine,
    experience_changes,
    experience_frames,
    experiences,
    is_postgresql,
    lock_transaction,
    store_meta,
)
from expres.services.memory.index import ExactIndex, RowFilter, RowMeta, RowSummary, make_index
from expres.services.memory.migrations import ensure_schema
from expres.services.memory.replication import live_rows, log_changes, notify_replicas, read_changes
from expres.services.memory.vectors import (
    decode_actions,
    decode_embedding,
    decode_embeddings,
    decode_floats,
    decode_tokens,
    encode_embedding,
    encode_floats,
    encode_tokens,
    unit_embeddings,
)

_log = logging.getLogger("expres.memory")

BUFFERS: tuple[BufferName, ...] = ("success", "failure")
_LOAD_CHUNK = 10_000


@dataclass
class SearchResult:
    """Hits of each query in one buffer; `ids` / `similarities` / `cycles` are queries x hits."""

    k: int
    size: int
    ids: np.ndarray
    similarities: np.ndarray
    cycles: np.ndarray


def default_k(buffer_size: int) -> int:
    """The paper's k = min(5, |B|/10), at least 1 (and never more than |B|)."""
    if buffer_size <= 0:
        return 0
    return min(buffer_size, max(1, min(5, buffer_size // 10)))


def _utc(timestamp: float) -> datetime:
    return datetime.fromtimestamp(timestamp, tz=timezone.utc)


def _cycles_of(index: ExactIndex, ids: np.ndarray) -> np.ndarray:
    """Insert cycles of indexed ids (any shape; the -1 padding of FAISS maps to the current cycle's 0)."""
    rows = index.rows
    flat = [int(rows.cycles[rows.row_of[int(i)]]) if i >= 0 else 0 for i in ids.ravel()]
    return np.asarray(flat, dtype=np.int64).reshape(ids.shape)


def _buffer_of(success: bool) -> BufferName:
    return "success" if success else "failure"


class ExperienceStore:
    def __init__(self, settings: MemorySettings, url: str) -> None:
        """Opens (or creates) the store at the SQLAlchemy `url` (`sqlite://`: in memory, for tests)."""
        self.settings = settings
        self.dim = settings.embedding_dim
        self.url = url
        parsed = make_url(url)
        # What messages name: the file for SQLite, the URL without its password for PostgreSQL.
        self.where = (
            parsed.database or ":memory:"
            if parsed.get_backend_name() == "sqlite"
            else parsed.render_as_string(hide_password=True)
        )
        self.engine = create_store_engine(url, settings.sqlite_synchronous)
        self.replicated = is_postgresql(self.engine)
        self.applied_seq = 0  # last change-feed seq applied to the indexes (PostgreSQL)
        self.last_catch_up = time.time()
        try:
            ensure_schema(self.engine, self.where)
        except BaseException:
            self.engine.dispose()
            raise
        self._write_lock = threading.Lock()
        self._index_lock = ReadWriteLock()
        self._capacity: dict[BufferName, int] = {
            "success": settings.success_capacity,
            "failure": settings.failure_capacity,
        }
        self.indexes: dict[BufferName, ExactIndex] = {
            buffer: make_index(
                settings.index_kind,
                self.dim,
                settings.ivf_nlist,
                settings.ivf_nprobe,
                settings.sq8_rerank,
                settings.binary_rerank,
            )
            for buffer in BUFFERS
        }
        self.cycle = 0
        self.encoder_id: str | None = None
        with self._writing() as connection:
            self._check_identity(connection)
            self._refresh_meta(connection)
            archived = [
                i for buffer in BUFFERS for i in self._archive_overflow(connection, buffer, time.time())
            ]
            self._log_changes(connection, archived)
        self._load_indexes()

    @classmethod
    def open(cls, settings: MemorySettings) -> ExperienceStore:
        return cls(settings, settings.store_url)

    def close(self) -> None:
        self.engine.dispose()

    # ---- transactions --------------------------------------------------------------------------

    @contextmanager
    def _writing(self) -> Iterator[Connection]:
        """A write transaction; on PostgreSQL it holds the store-wide write lock until it commits."""
        with self.engine.begin() as connection:
            lock_transaction(connection, WRITE_LOCK)
            yield connection

    def _refresh_meta(self, connection: Connection) -> None:
        """The cycle counter and encoder id as committed (another replica may have moved them)."""
        self.cycle = int(self._meta(connection, "cycle") or 0)
        self.encoder_id = self._meta(connection, "encoder_id")

    def _log_changes(self, connection: Connection, ids: Sequence[int]) -> None:
        if self.replicated:
            log_changes(connection, ids)

    def catch_up(self) -> int:
        """Brings the indexes up to the change feed's head (PostgreSQL); returns the changes applied.

        Idempotent and order-free: each touched id is removed from both indexes and re-added where the
        database now holds it live, so an id seen twice, or a local write already applied, is harmless.
        It runs under the write lock, so no local write interleaves with the read and the apply."""
        if not self.replicated:
            return 0
        with self._write_lock:
            return self._catch_up_locked()

    def _catch_up_locked(self) -> int:
        with self.engine.connect() as connection:
            changes = read_changes(connection, self.applied_seq)
            touched = sorted({change.experience_id for change in changes})
            live = live_rows(connection, touched)
            self._refresh_meta(connection)
        with self._index_lock.writing():
            for buffer in BUFFERS:
                self.indexes[buffer].remove(touched)
                rows = [row for row in live if _buffer_of(row.success) == buffer]
                if rows:
                    self._add_rows(buffer, rows)
        if changes:  # the head read, whatever order the rows came in
            self.applied_seq = max(change.seq for change in changes)
        self.last_catch_up = time.time()
        return len(changes)

    def _catch_up_after_commit(self) -> None:
        """The write is committed and acknowledged whatever happens here: if reading the feed fails
        (the database just went away), the change feed's next catch-up applies it."""
        try:
            self._catch_up_locked()
        except SQLAlchemyError as error:
            _log.warning("catch-up after a committed write failed (the feed will retry): %s", error)

    # ---- start-up ------------------------------------------------------------------------------

    @staticmethod
    def _meta(connection: Connection, key: str) -> str | None:
        return connection.execute(select(store_meta.c.value).where(store_meta.c.key == key)).scalar()

    @staticmethod
    def _set_meta(connection: Connection, key: str, value: str) -> None:
        existing = connection.execute(select(store_meta.c.key).where(store_meta.c.key == key)).scalar()
        if existing is None:
            connection.execute(insert(store_meta).values(key=key, value=value))
        else:
            connection.execute(update(store_meta).where(store_meta.c.key == key).values(value=value))

    def _check_identity(self, connection: Connection) -> None:
        """A store keeps one embedding space: its dimension and encoder cannot change under it."""
        stored_dim = self._meta(connection, "embedding_dim")
        if stored_dim is None:
            self._set_meta(connection, "embedding_dim", str(self.dim))
        elif int(stored_dim) != self.dim:
            raise ValueError(
                f"embedding_dim: the store at {self.where} holds {stored_dim}-dimensional embeddings but "
                f"EXPRES_EMBEDDING_DIM is {self.dim}; use another data directory for another encoder"
            )
        stored_encoder = self._meta(connection, "encoder_id")
        configured = self.settings.encoder_id
        if configured is not None:
            if stored_encoder is not None and stored_encoder != configured:
                raise ValueError(
                    f"encoder_id: the store at {self.where} holds embeddings of encoder {stored_encoder!r} "
                    f"but EXPRES_ENCODER_ID is {configured!r}; embedding spaces cannot be mixed"
                )
            self._set_meta(connection, "encoder_id", configured)

    def _add_rows(self, buffer: BufferName, rows: Sequence[Any]) -> None:
        """Adds database rows (the SUMMARY_COLUMNS) to a buffer's index."""
        vectors = np.stack([decode_embedding(row.embedding, self.dim) for row in rows])
        metas = [
            RowMeta(
                row.task, row.domain, row.source, row.episode_id, row.cycle, row.step_index, row.instruction
            )
            for row in rows
        ]
        self.indexes[buffer].add([row.id for row in rows], vectors, metas)

    def _load_indexes(self) -> None:
        """Rebuilds each buffer's index from the database, then verifies it holds exactly the buffer's
        rows. On PostgreSQL rows, verification and the feed's head come from one snapshot (REPEATABLE
        READ), so replicas writing meanwhile are picked up by the first catch-up, not missed."""
        options: dict[str, Any] = {"isolation_level": "REPEATABLE READ"} if self.replicated else {}
        with self.engine.connect().execution_options(**options) as connection:
            if self.replicated:
                head = connection.execute(select(func.max(experience_changes.c.seq))).scalar()
            for buffer in BUFFERS:
                query = (
                    select(*SUMMARY_COLUMNS)
                    .where(experiences.c.success == (buffer == "success"), experiences.c.archived.is_(False))
                    .order_by(experiences.c.id)
                )
                result = connection.execution_options(yield_per=_LOAD_CHUNK).execute(query)
                for rows in result.partitions():
                    self._add_rows(buffer, rows)
            problems = self._verify(connection)
            if self.replicated:
                self.applied_seq = int(head or 0)
        if problems:
            raise RuntimeError(f"index out of step with the database after rebuild: {problems}")

    def verify(self) -> dict[str, str]:
        """Compares each index with the database (counts and id sets); returns the mismatches (empty: in
        step). On a PostgreSQL replica a mismatch can be the catch-up lag: call `catch_up` first."""
        with self.engine.connect() as connection:
            return self._verify(connection)

    def _verify(self, connection: Connection) -> dict[str, str]:
        problems: dict[str, str] = {}
        with self._index_lock.reading():
            for buffer in BUFFERS:
                stored = connection.execute(
                    select(experiences.c.id).where(
                        experiences.c.success == (buffer == "success"), experiences.c.archived.is_(False)
                    )
                ).scalars()
                stored_ids = set(stored)
                indexed_ids = set(self.indexes[buffer].rows.row_of)
                if stored_ids != indexed_ids:
                    problems[buffer] = (
                        f"{len(stored_ids)} rows in the database, {len(indexed_ids)} in the index, "
                        f"{len(stored_ids ^ indexed_ids)} differ"
                    )
        return problems

    # ---- writes --------------------------------------------------------------------------------

    def _refuse_stored_episodes(self, connection: Connection, episode_ids: set[str]) -> None:
        stored = connection.execute(
            select(experiences.c.episode_id).where(experiences.c.episode_id.in_(sorted(episode_ids))).limit(1)
        ).scalar()
        if stored is not None:
            raise ConflictError(
                f"episode {stored!r} is already stored; an episode is written once, use a new episode id"
            )

    def _archive_overflow(self, connection: Connection, buffer: BufferName, now: float) -> list[int]:
        """FIFO: archives the oldest experiences of a buffer beyond its capacity; returns their ids."""
        in_buffer = and_(experiences.c.success == (buffer == "success"), experiences.c.archived.is_(False))
        count = connection.execute(
            select(func.count()).select_from(experiences).where(in_buffer)
        ).scalar_one()
        overflow = count - self._capacity[buffer]
        if overflow <= 0:
            return []
        oldest = list(
            connection.execute(
                select(experiences.c.id).where(in_buffer).order_by(experiences.c.id).limit(overflow)
            ).scalars()
        )
        connection.execute(
            update(experiences).where(experiences.c.id.in_(oldest)).values(archived=True, archived_at=now)
        )
        return oldest

    def _purge_archive(self, connection: Connection) -> None:
        retention = self.settings.archive_retention
        if retention is None:
            return
        archived = experiences.c.archived.is_(True)
        count = connection.execute(select(func.count()).select_from(experiences).where(archived)).scalar_one()
        if count > retention:
            oldest = list(
                connection.execute(
                    select(experiences.c.id)
                    .where(archived)
                    .order_by(experiences.c.id)
                    .limit(count - retention)
                ).scalars()
            )
            self._delete_rows(connection, oldest)

    @staticmethod
    def _delete_rows(connection: Connection, ids: Sequence[int]) -> None:
        """Deletes experiences and their frames. The frames go first and explicitly: the foreign key's
        cascade would take them too, but only where SQLite's connection enforces foreign keys."""
        for start in range(0, len(ids), ID_CHUNK):
            chunk = ids[start : start + ID_CHUNK]
            connection.execute(delete(experience_frames).where(experience_frames.c.experience_id.in_(chunk)))
            connection.execute(delete(experiences).where(experiences.c.id.in_(chunk)))

    def check_encoder(self, encoder_ids: Sequence[str], field: str) -> str:
        """The one encoder of the request, which must be the store's (409 otherwise)."""
        distinct = sorted(set(encoder_ids))
        if len(distinct) > 1:
            raise InvalidInputError(field, f"one request must use one encoder; got {distinct}")
        requested = distinct[0]
        if self.encoder_id is not None and requested != self.encoder_id:
            raise ConflictError(
                f"{field}: this store holds embeddings of encoder {self.encoder_id!r}, got {requested!r}; "
                "embedding spaces of different encoders cannot be mixed"
            )
        return requested

    def insert(self, items: Sequence[ExperienceIn], new_episodes: bool = False) -> InsertExperiencesResponse:
        """Stores the experiences durably, with the frames of those that carry one (one transaction),
        then makes them retrievable; with `new_episodes`, nothing is stored (409) if one of their
        episode ids already is."""
        if not items:
            raise InvalidInputError("items", "expected at least one experience")
        vectors = unit_embeddings([item.embedding for item in items], self.dim, "items.{index}.embedding")
        dtype = self.settings.embedding_dtype
        # The index holds what SQLite holds (float16-rounded when so stored), so retrieval gives the
        # same answers before and after a restart rebuilds the index from the database.
        blobs = [encode_embedding(vector, dtype) for vector in vectors]
        vectors = decode_embeddings(blobs, self.dim)
        framed = [(position, item.frame) for position, item in enumerate(items) if item.frame is not None]
        pixels = [frame.pixel_bytes() for _, frame in framed]
        with self._write_lock:
            with self._writing() as connection:
                if self.replicated:
                    self._refresh_meta(connection)  # under the lock: another replica's cycle and encoder
                encoder_id = self.check_encoder([item.encoder_id for item in items], "items.encoder_id")
                now = time.time()
                rows = [
                    {
                        "encoder_id": encoder_id,
                        "embedding": blobs[index],
                        "instruction": item.instruction,
                        "instruction_tokens": encode_tokens(item.instruction_tokens),
                        "task": item.task,
                        "domain": item.domain,
                        "episode_id": item.episode_id,
                        "step_index": item.step_index,
                        "action_chunk": encode_floats(item.action_chunk),
                        "state": encode_floats(item.state),
                        "success": item.success,
                        "source": item.source,
                        "cycle": self.cycle,
                        "created_at": now,
                        "archived": False,
                    }
                    for index, item in enumerate(items)
                ]
                if new_episodes:
                    self._refuse_stored_episodes(connection, {item.episode_id for item in items})
                if self.encoder_id is None:
                    self._set_meta(connection, "encoder_id", encoder_id)
                returned = connection.execute(
                    insert(experiences).returning(experiences.c.id, sort_by_parameter_order=True), rows
                )
                ids = [row.id for row in returned]
                if framed:  # before the archive purge, which may delete some of these experiences again
                    connection.execute(
                        insert(experience_frames),
                        [
                            {
                                "experience_id": ids[position],
                                "height": frame.height,
                                "width": frame.width,
                                "pixels": data,
                            }
                            for (position, frame), data in zip(framed, pixels, strict=True)
                        ],
                    )
                archived = {buffer: self._archive_overflow(connection, buffer, now) for buffer in BUFFERS}
                self._purge_archive(connection)
                archived_ids = {i for buffer_ids in archived.values() for i in buffer_ids}
                self._log_changes(connection, ids + sorted(archived_ids))
                cycle = self.cycle
            # Committed (durable): only now does the in-memory state follow.
            self.encoder_id = encoder_id
            if self.replicated:
                self._catch_up_after_commit()
                return InsertExperiencesResponse(ids=ids, archived_ids=sorted(archived_ids), cycle=cycle)
            with self._index_lock.writing():
                for buffer in BUFFERS:
                    self.indexes[buffer].remove(archived[buffer])
                    keep = [
                        position
                        for position, item in enumerate(items)
                        if _buffer_of(item.success) == buffer and ids[position] not in archived_ids
                    ]
                    if keep:
                        self.indexes[buffer].add(
                            [ids[p] for p in keep],
                            vectors[keep],
                            [
                                RowMeta(
                                    items[p].task,
                                    items[p].domain,
                                    items[p].source,
                                    items[p].episode_id,
                                    self.cycle,
                                    items[p].step_index,
                                    items[p].instruction,
                                )
                                for p in keep
                            ],
                        )
        return InsertExperiencesResponse(ids=ids, archived_ids=sorted(archived_ids), cycle=self.cycle)

    def _delete_where(self, condition: Any) -> int:
        with self._write_lock:
            with self._writing() as connection:
                doomed = list(connection.execute(select(experiences.c.id).where(condition)).scalars())
                if doomed:
                    self._delete_rows(connection, doomed)
                    self._log_changes(connection, doomed)
            if self.replicated:
                self._catch_up_after_commit()
                return len(doomed)
            with self._index_lock.writing():
                for buffer in BUFFERS:
                    self.indexes[buffer].remove(doomed)
        return len(doomed)

    def delete(self, experience_id: int) -> None:
        """Deletes one experience (archived or not); a buffer is not refilled from the archive."""
        if self._delete_where(experiences.c.id == experience_id) == 0:
            raise NotFoundError(f"experience {experience_id} not found")

    def delete_episode(self, episode_id: str) -> int:
        deleted = self._delete_where(experiences.c.episode_id == episode_id)
        if deleted == 0:
            raise NotFoundError(f"episode {episode_id!r} has no experiences")
        return deleted

    def advance_cycle(self, expected_cycle: int | None = None) -> int:
        """Counts one more adaptation cycle (the trainer calls it once per adaptation)."""
        with self._write_lock:
            with self._writing() as connection:
                cycle = int(self._meta(connection, "cycle") or 0)  # another replica may have advanced it
                if expected_cycle is not None and expected_cycle != cycle:
                    raise ConflictError(
                        f"expected_cycle: the counter is at {cycle}, not {expected_cycle} (already advanced?)"
                    )
                self._set_meta(connection, "cycle", str(cycle + 1))
                if self.replicated:  # the other replicas refresh their counter on the wake-up
                    notify_replicas(connection)
            self.cycle = cycle + 1
            return self.cycle

    # ---- reads ---------------------------------------------------------------------------------

    def _experience(self, row: Any, include_embedding: bool) -> Experience:
        placement: Placement = "archived" if row.archived else _buffer_of(row.success)
        return Experience(
            id=row.id,
            encoder_id=row.encoder_id,
            embedding=decode_embedding(row.embedding, self.dim).tolist() if include_embedding else None,
            instruction=row.instruction,
            instruction_tokens=decode_tokens(row.instruction_tokens),
            task=row.task,
            domain=row.domain,
            episode_id=row.episode_id,
            step_index=row.step_index,
            action_chunk=decode_actions(row.action_chunk),
            state=decode_floats(row.state),
            success=row.success,
            source=row.source,
            placement=placement,
            cycle=row.cycle,
            created_at=_utc(row.created_at),
        )

    def get_many(
        self, ids: Sequence[int], include_embedding: bool = True, field: str = "ids", missing_ok: bool = False
    ) -> list[Experience]:
        """Records in the order of `ids`; an unknown id is a NotFoundError naming it, or, with
        `missing_ok`, left out (a search hit deleted since: by another replica, within its lag)."""
        wanted = [int(i) for i in ids]
        found: dict[int, Experience] = {}
        with self.engine.connect() as connection:
            for start in range(0, len(wanted), 900):  # SQLite's bound-parameter limit
                chunk = wanted[start : start + 900]
                for row in connection.execute(select(experiences).where(experiences.c.id.in_(chunk))):
                    found[row.id] = self._experience(row, include_embedding)
        missing = [i for i in wanted if i not in found]
        if missing and not missing_ok:
            raise NotFoundError(f"{field}: experience(s) {missing[:20]} not found")
        return [found[i] for i in wanted if i in found]

    def get(self, experience_id: int, include_embedding: bool = True) -> Experience:
        return self.get_many([experience_id], include_embedding, field="id")[0]

    def frames(self, ids: Sequence[int]) -> FramesResponse:
        """The stored frames of `ids`, in their order (each id once); `missing`: the ids without one
        (not stored, or stored without a frame), in their order too. Archived experiences keep theirs."""
        wanted = list(dict.fromkeys(int(i) for i in ids))
        found: dict[int, EncoderFrame] = {}
        with self.engine.connect() as connection:
            for start in range(0, len(wanted), ID_CHUNK):
                query = select(experience_frames).where(
                    experience_frames.c.experience_id.in_(wanted[start : start + ID_CHUNK])
                )
                for row in connection.execute(query):
                    # Validated on insert: built as stored, not decoded and checked again.
                    found[row.experience_id] = EncoderFrame.model_construct(
                        height=row.height, width=row.width, data=base64.b64encode(row.pixels).decode("ascii")
                    )
        return FramesResponse(
            frames=[StoredFrame(id=i, frame=found[i]) for i in wanted if i in found],
            missing=[i for i in wanted if i not in found],
        )

    def list(
        self,
        *,
        task: str | None = None,
        domain: str | None = None,
        source: str | None = None,
        episode_id: str | None = None,
        success: bool | None = None,
        placement: Placement | None = None,
        cycle: int | None = None,
        min_cycle: int | None = None,
        include_embedding: bool = False,
        limit: int = 100,
        cursor: str | None = None,
    ) -> Page[Experience]:
        """Experiences in id (insertion) order matching every given filter; `cursor` continues a listing."""
        conditions = []
        for column, value in (
            (experiences.c.task, task),
            (experiences.c.domain, domain),
            (experiences.c.source, source),
            (experiences.c.episode_id, episode_id),
            (experiences.c.success, success),
            (experiences.c.cycle, cycle),
        ):
            if value is not None:
                conditions.append(column == value)
        if min_cycle is not None:
            conditions.append(experiences.c.cycle >= min_cycle)
        if placement == "archived":
            conditions.append(experiences.c.archived.is_(True))
        elif placement is not None:
            conditions += [
                experiences.c.archived.is_(False),
                experiences.c.success == (placement == "success"),
            ]
        after = 0
        if cursor is not None:
            position = decimal(cursor)
            if position is None or position > SQLITE_INT_MAX:
                raise InvalidInputError("cursor", "expected the next_cursor of a previous page")
            after = position
        where = and_(*conditions) if conditions else None
        with self.engine.connect() as connection:
            count_query = select(func.count()).select_from(experiences)
            page_query = (
                select(experiences)
                .where(experiences.c.id > after)
                .order_by(experiences.c.id)
                .limit(limit + 1)
            )
            if where is not None:
                count_query = count_query.where(where)
                page_query = page_query.where(where)
            total = connection.execute(count_query).scalar_one()
            rows = list(connection.execute(page_query))
        items = [self._experience(row, include_embedding) for row in rows[:limit]]
        next_cursor = str(items[-1].id) if len(rows) > limit else None
        return Page[Experience](items=items, next_cursor=next_cursor, total=total)

    def domains(self, episode_ids: Sequence[str] | None = None, cycle: int | None = None) -> Sequence[str]:
        """The distinct domains (sites) of the given episodes' experiences, or of one cycle's, sorted."""
        conditions = []
        if cycle is not None:
            conditions.append(experiences.c.cycle == cycle)
        found: set[str] = set()
        with self.engine.connect() as connection:
            if episode_ids is None:
                query = select(experiences.c.domain).distinct()
                found.update(
                    connection.execute(query.where(and_(*conditions)) if conditions else query).scalars()
                )
            else:
                unique = sorted(set(episode_ids))
                for start in range(0, len(unique), ID_CHUNK):
                    query = (
                        select(experiences.c.domain)
                        .distinct()
                        .where(experiences.c.episode_id.in_(unique[start : start + ID_CHUNK]), *conditions)
                    )
                    found.update(connection.execute(query).scalars())
        return sorted(found)

    def buffer_size(self, buffer: BufferName) -> int:
        with self._index_lock.reading():
            return len(self.indexes[buffer])

    def query_vectors(self, queries: Sequence[Sequence[float]], encoder_id: str, field: str) -> np.ndarray:
        """Validated unit query matrix; the encoder must be the store's."""
        self.check_encoder([encoder_id], "encoder_id")
        return unit_embeddings(queries, self.dim, field)

    def search(
        self, buffer: BufferName, queries: np.ndarray, k: int | None, row_filter: RowFilter
    ) -> SearchResult:
        """Top-k of each query in one buffer; k None applies the paper's rule, a larger k is clamped."""
        with self._index_lock.reading():
            index = self.indexes[buffer]
            size = index.rows.count(row_filter)
            k_used = default_k(size) if k is None else min(k, size)
            similarities, ids = index.search(queries, k_used, row_filter)
            cycles = _cycles_of(index, ids)
        return SearchResult(k=k_used, size=size, ids=ids, similarities=similarities, cycles=cycles)

    def scan_rows(self, buffers: Sequence[BufferName]) -> float:
        """What one query's search of these buffers costs, in float32 rows read (`ExactIndex.scan_rows`).
        Read without the index lock: an estimate for choosing where to search, never waited for."""
        return sum(self.indexes[buffer].scan_rows() for buffer in set(buffers))

    @property
    def writing(self) -> bool:
        """Whether a write holds or waits for the index (a search now would wait for it)."""
        return self._index_lock.writer_active_or_waiting

    def summaries(self, buffer: BufferName, ids: Sequence[int]) -> dict[int, RowSummary]:
        """Task, domain, episode and step of indexed experiences, from memory (no database read)."""
        found: dict[int, RowSummary] = {}
        with self._index_lock.reading():
            rows = self.indexes[buffer].rows
            for experience_id in map(int, ids):
                if experience_id in rows.row_of:
                    found[experience_id] = rows.summary(experience_id)
        # Evicted since the search: still in the database (archived). Deleted since (by this or, within
        # its replication lag, another replica): left out, the caller drops the hit.
        missing = sorted(set(map(int, ids)) - found.keys())
        for record in self.get_many(missing, include_embedding=False, missing_ok=True) if missing else []:
            found[record.id] = RowSummary(record.task, record.domain, record.episode_id, record.step_index)
        return found

    def candidates(self, buffer: BufferName, row_filter: RowFilter) -> tuple[np.ndarray, np.ndarray]:
        """(ids ascending, their insert cycles) of a buffer's experiences passing the filter."""
        with self._index_lock.reading():
            rows = self.indexes[buffer].rows
            ids = rows.matching_ids(row_filter)
            cycles = _cycles_of(self.indexes[buffer], ids)
        return ids, cycles

    def weights(self, cycles: np.ndarray) -> np.ndarray:
        """w_i = exp(-lambda * (current cycle - insert cycle)), paper 4.2."""
        return np.exp(-self.settings.decay_lambda * (self.cycle - cycles.astype(np.float64)))

    def stats(self) -> StatsResponse:
        with self.engine.connect() as connection:
            payload = (
                func.length(experiences.c.embedding)
                + func.length(experiences.c.action_chunk)
                + func.length(experiences.c.instruction_tokens)
                + func.coalesce(func.length(experiences.c.state), 0)
            )
            total, archived, payload_sum = connection.execute(
                select(
                    func.count(),
                    func.coalesce(func.sum(experiences.c.archived.cast(Integer)), 0),
                    func.coalesce(func.sum(payload), 0),
                )
            ).one()
            embedding_sum = connection.execute(
                select(func.coalesce(func.sum(func.length(experiences.c.embedding)), 0))
            ).scalar_one()
            frames = connection.execute(select(func.count()).select_from(experience_frames)).scalar_one()
        per_experience = payload_sum / total if total else 0.0
        labels_per_experience = (payload_sum - embedding_sum) / total if total else 0.0
        raw = RAW_IMAGE_BYTES + labels_per_experience
        embedding_bytes = self.dim * np.dtype(self.settings.embedding_dtype).itemsize
        return StatsResponse(
            encoder_id=self.encoder_id,
            embedding_dim=self.dim,
            embedding_dtype=self.settings.embedding_dtype,
            index_kind=self.settings.index_kind,
            cycle=self.cycle,
            buffers={
                buffer: BufferStats(count=self.buffer_size(buffer), capacity=self._capacity[buffer])
                for buffer in BUFFERS
            },
            archived=int(archived),
            frames=int(frames),
            total=int(total),
            bytes_on_disk=self.bytes_on_disk(),
            bytes_per_experience=per_experience,
            raw_bytes_per_experience=raw if total else float(RAW_IMAGE_BYTES),
            compression_ratio=(raw / per_experience) if per_experience else None,
            embedding_compression_ratio=RAW_IMAGE_BYTES / embedding_bytes,
        )

    def bytes_on_disk(self) -> int:
        """The database's size: the SQLite file with its WAL, or the PostgreSQL database."""
        if self.replicated:
            with self.engine.connect() as connection:
                return int(
                    connection.execute(text("SELECT pg_database_size(current_database())")).scalar_one()
                )
        if self.url == IN_MEMORY_URL:
            return 0
        db_path = Path(make_url(self.url).database or "")
        return sum(
            path.stat().st_size
            for path in (db_path, Path(f"{db_path}-wal"), Path(f"{db_path}-shm"))
            if path.exists()
        )
