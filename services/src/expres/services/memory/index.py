"""In-memory vector indexes over one buffer: exact brute-force inner product, FAISS IVF-Flat, or a
quantised scan (8-bit or 1-bit codes) whose short list is re-ranked exactly.

Why not `faiss.IndexFlatIP` for exact search: measured on this 2-core machine, a single query over
10^5 x 1024 took 38 ms in IndexFlatIP against 16 ms for one BLAS matrix-vector product (FAISS scans
one query on one thread); `expres bench memory` prints both. The exact index is therefore a float32
matrix searched with BLAS; FAISS provides the approximate index for large buffers.

Rows are kept compact (a removed row is replaced by the last one), so the matrix never has holes; the
order of rows means nothing: FIFO order is the id order kept in SQLite. These classes are not
thread-safe: the store guards them with a readers-writer lock.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

SOURCE_CODES = {"demonstration": 0, "policy": 1}


@dataclass(frozen=True)
class RowMeta:
    """What filters look at, kept beside each vector so filtering needs no database query."""

    task: str
    domain: str
    source: str
    episode_id: str
    cycle: int
    step_index: int = 0
    instruction: str = ""


@dataclass(frozen=True)
class RowFilter:
    task: str | None = None
    domain: str | None = None
    source: str | None = None
    instruction: str | None = None
    since_cycle: int | None = None  # keep only experiences inserted in this cycle or later (-E)
    before_cycle: int | None = None  # keep only experiences inserted in an earlier cycle (replay)
    exclude_ids: frozenset[int] = field(default_factory=frozenset)
    exclude_episode_ids: frozenset[str] = field(default_factory=frozenset)

    def is_empty(self) -> bool:
        return (
            self.task is None
            and self.domain is None
            and self.instruction is None
            and self.source is None
            and self.since_cycle is None
            and self.before_cycle is None
            and not self.exclude_ids
            and not self.exclude_episode_ids
        )


class _Interner:
    """Strings to small ints, so a filter is one vectorised comparison."""

    def __init__(self) -> None:
        self.codes: dict[str, int] = {}
        self.values: list[str] = []

    def code(self, value: str) -> int:
        code = self.codes.get(value)
        if code is None:
            code = self.codes[value] = len(self.values)
            self.values.append(value)
        return code

    def lookup(self, value: str) -> int:
        return self.codes.get(value, -1)


@dataclass(frozen=True)
class RowSummary:
    task: str
    domain: str
    episode_id: str
    step_index: int


_COLUMNS = ("ids", "cycles", "sources", "tasks", "domains", "episodes", "steps", "instructions")


class RowTable:
    """Ids and filter metadata of the rows, with id -> row lookup and compacting removal."""

    def __init__(self) -> None:
        self.n = 0
        self.ids = np.empty(0, dtype=np.int64)
        self.cycles = np.empty(0, dtype=np.int32)
        self.sources = np.empty(0, dtype=np.int8)
        self.tasks = np.empty(0, dtype=np.int32)
        self.domains = np.empty(0, dtype=np.int32)
        self.episodes = np.empty(0, dtype=np.int32)
        self.steps = np.empty(0, dtype=np.int32)
        self.instructions = np.empty(0, dtype=np.int32)
        self.row_of: dict[int, int] = {}
        self._task_codes = _Interner()
        self._domain_codes = _Interner()
        self._episode_codes = _Interner()
        self._instruction_codes = _Interner()

    def _ensure(self, needed: int) -> None:
        if needed <= len(self.ids):
            return
        size = max(needed, 2 * len(self.ids), 64)
        for name in _COLUMNS:
            old = getattr(self, name)
            grown = np.empty(size, dtype=old.dtype)
            grown[: self.n] = old[: self.n]
            setattr(self, name, grown)

    def add(self, ids: Sequence[int], metas: Sequence[RowMeta]) -> np.ndarray:
        """Appends the rows; returns their positions."""
        count = len(ids)
        self._ensure(self.n + count)
        positions = np.arange(self.n, self.n + count)
        for position, experience_id, meta in zip(positions, ids, metas, strict=True):
            if experience_id in self.row_of:
                raise ValueError(f"id {experience_id} is already in the index")
            self.ids[position] = experience_id
            self.cycles[position] = meta.cycle
            self.sources[position] = SOURCE_CODES[meta.source]
            self.tasks[position] = self._task_codes.code(meta.task)
            self.domains[position] = self._domain_codes.code(meta.domain)
            self.episodes[position] = self._episode_codes.code(meta.episode_id)
            self.steps[position] = meta.step_index
            self.instructions[position] = self._instruction_codes.code(meta.instruction)
            self.row_of[int(experience_id)] = int(position)
        self.n += count
        return positions

    def summary(self, experience_id: int) -> RowSummary:
        """What a retrieval hit reports without a database read; KeyError for an id not indexed."""
        row = self.row_of[int(experience_id)]
        return RowSummary(
            task=self._task_codes.values[self.tasks[row]],
            domain=self._domain_codes.values[self.domains[row]],
            episode_id=self._episode_codes.values[self.episodes[row]],
            step_index=int(self.steps[row]),
        )

    def remove(self, ids: Iterable[int]) -> list[tuple[int, int]]:
        """Removes the rows of `ids` present; returns the (destination, source) row moves done to stay
        compact, which vector storage must replay in order."""
        moves: list[tuple[int, int]] = []
        for experience_id in ids:
            row = self.row_of.pop(int(experience_id), None)
            if row is None:
                continue
            last = self.n - 1
            if row != last:
                for name in _COLUMNS:
                    array = getattr(self, name)
                    array[row] = array[last]
                self.row_of[int(self.ids[row])] = row
                moves.append((row, last))
            self.n -= 1
        return moves

    def mask(self, row_filter: RowFilter) -> np.ndarray | None:
        """Boolean mask of the rows passing the filter; None when the filter keeps everything."""
        if row_filter.is_empty():
            return None
        keep = np.ones(self.n, dtype=bool)
        if row_filter.task is not None:
            keep &= self.tasks[: self.n] == self._task_codes.lookup(row_filter.task)
        if row_filter.domain is not None:
            keep &= self.domains[: self.n] == self._domain_codes.lookup(row_filter.domain)
        if row_filter.instruction is not None:
            keep &= self.instructions[: self.n] == self._instruction_codes.lookup(row_filter.instruction)
        if row_filter.source is not None:
            keep &= self.sources[: self.n] == SOURCE_CODES[row_filter.source]
        if row_filter.since_cycle is not None:
            keep &= self.cycles[: self.n] >= row_filter.since_cycle
        if row_filter.before_cycle is not None:
            keep &= self.cycles[: self.n] < row_filter.before_cycle
        for experience_id in row_filter.exclude_ids:
            row = self.row_of.get(experience_id)
            if row is not None:
                keep[row] = False
        if row_filter.exclude_episode_ids:
            codes = [self._episode_codes.lookup(episode) for episode in row_filter.exclude_episode_ids]
            keep &= ~np.isin(self.episodes[: self.n], codes)
        return keep

    def count(self, row_filter: RowFilter) -> int:
        mask = self.mask(row_filter)
        return self.n if mask is None else int(mask.sum())

    def matching_ids(self, row_filter: RowFilter) -> np.ndarray:
        """Ids passing the filter, in ascending order (deterministic for seeded sampling)."""
        mask = self.mask(row_filter)
        ids = self.ids[: self.n] if mask is None else self.ids[: self.n][mask]
        return np.sort(ids)


def _empty_hits(queries: int) -> tuple[np.ndarray, np.ndarray]:
    return np.empty((queries, 0), dtype=np.float32), np.empty((queries, 0), dtype=np.int64)


def _top_k(similarities: np.ndarray, k: int) -> np.ndarray:
    """Column indices of the k largest values per row, best first."""
    if k < similarities.shape[1]:
        part = np.argpartition(-similarities, k - 1, axis=1)[:, :k]
    else:
        part = np.broadcast_to(
            np.arange(similarities.shape[1]), (similarities.shape[0], similarities.shape[1])
        )
    order = np.argsort(-np.take_along_axis(similarities, part, axis=1), axis=1, kind="stable")
    return np.take_along_axis(part, order, axis=1)


class ExactIndex:
    """Brute-force inner product over a compact float32 matrix (exact top-k)."""

    kind = "exact"

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self.rows = RowTable()
        self._vectors = np.empty((0, dim), dtype=np.float32)

    def __len__(self) -> int:
        return self.rows.n

    def scan_rows(self) -> float:
        """What one query's search costs, in float32 rows read (the unit of an exact scan)."""
        return float(self.rows.n)

    def add(self, ids: Sequence[int], vectors: np.ndarray, metas: Sequence[RowMeta]) -> None:
        positions = self.rows.add(ids, metas)
        needed = self.rows.n
        if needed > len(self._vectors):
            grown = np.empty((max(needed, 2 * len(self._vectors), 64), self.dim), dtype=np.float32)
            grown[: needed - len(ids)] = self._vectors[: needed - len(ids)]
            self._vectors = grown
        self._vectors[positions] = vectors

    def remove(self, ids: Iterable[int]) -> None:
        for destination, source in self.rows.remove(ids):
            self._move(destination, source)

    def _move(self, destination: int, source: int) -> None:
        """Row `source` now lives at `destination` (compacting removal): whatever is kept per row follows."""
        self._vectors[destination] = self._vectors[source]

    def vectors_of(self, ids: Sequence[int]) -> np.ndarray:
        return self._vectors[[self.rows.row_of[int(i)] for i in ids]]

    def search(self, queries: np.ndarray, k: int, row_filter: RowFilter) -> tuple[np.ndarray, np.ndarray]:
        """(similarities, ids), each queries x min(k, matching rows), best first."""
        n = self.rows.n
        mask = self.rows.mask(row_filter)
        candidates = n if mask is None else int(mask.sum())
        k = min(k, candidates)
        if k <= 0:
            return _empty_hits(len(queries))
        if mask is None:
            similarities = queries @ self._vectors[:n].T
            row_ids = self.rows.ids[:n]
        elif candidates < n // 2:
            # Few candidates: gathering them is cheaper than scoring every row.
            rows = np.flatnonzero(mask)
            similarities = queries @ self._vectors[rows].T
            row_ids = self.rows.ids[rows]
        else:
            similarities = queries @ self._vectors[:n].T
            similarities[:, ~mask] = -np.inf
            row_ids = self.rows.ids[:n]
        columns = _top_k(similarities, k)
        return np.take_along_axis(similarities, columns, axis=1), row_ids[columns]


class IvfIndex(ExactIndex):
    """FAISS IVF-Flat (inner product) for large buffers; exact until it holds enough vectors to train.

    Trained once, on the vectors present when the buffer first reaches 40 per cell; later inserts are
    assigned to the trained cells (a store restart retrains on what is then present).
    """

    kind = "ivf"

    def __init__(self, dim: int, nlist: int, nprobe: int) -> None:
        super().__init__(dim)
        self.nlist = nlist
        self.nprobe = nprobe
        self.train_size = 40 * nlist  # FAISS wants >= 39 training points per cell
        self._ivf: object | None = None

    @property
    def trained(self) -> bool:
        return self._ivf is not None

    def scan_rows(self) -> float:
        if self._ivf is None:
            return super().scan_rows()
        return self.rows.n * self.nprobe / self.nlist + self.nlist  # the probed cells and the centroids

    def add(self, ids: Sequence[int], vectors: np.ndarray, metas: Sequence[RowMeta]) -> None:
        if self._ivf is None:
            super().add(ids, vectors, metas)
            if self.rows.n >= self.train_size:
                self._train()
            return
        self.rows.add(ids, metas)
        self._ivf.add_with_ids(np.ascontiguousarray(vectors), np.asarray(ids, dtype=np.int64))  # type: ignore[attr-defined]

    def _train(self) -> None:
        import faiss

        vectors = self._vectors[: self.rows.n]
        quantizer = faiss.IndexFlatIP(self.dim)
        ivf = faiss.IndexIVFFlat(quantizer, self.dim, self.nlist, faiss.METRIC_INNER_PRODUCT)
        # 64 points per cell trains k-means well enough at a quarter of FAISS's default cost (256);
        # a fixed seed keeps it repeatable.
        sample = np.random.default_rng(0).permutation(len(vectors))[: 64 * self.nlist]
        ivf.train(np.ascontiguousarray(vectors[np.sort(sample)]))
        ivf.set_direct_map_type(faiss.DirectMap.Hashtable)  # type: ignore[attr-defined]  # needed to remove ids
        ivf.add_with_ids(np.ascontiguousarray(vectors), self.rows.ids[: self.rows.n].copy())
        self._ivf = ivf
        self._vectors = np.empty((0, self.dim), dtype=np.float32)

    def remove(self, ids: Iterable[int]) -> None:
        if self._ivf is None:
            super().remove(ids)
            return
        import faiss

        present = [int(i) for i in ids if int(i) in self.rows.row_of]
        self.rows.remove(present)
        if present:
            # The hashtable direct map accepts only an IDSelectorArray, which points into `doomed`.
            doomed = np.asarray(present, dtype=np.int64)
            self._ivf.remove_ids(faiss.IDSelectorArray(len(doomed), faiss.swig_ptr(doomed)))  # type: ignore[attr-defined]

    def vectors_of(self, ids: Sequence[int]) -> np.ndarray:
        if self._ivf is None:
            return super().vectors_of(ids)
        return np.stack([self._ivf.reconstruct(int(i)) for i in ids])  # type: ignore[attr-defined]

    def search(self, queries: np.ndarray, k: int, row_filter: RowFilter) -> tuple[np.ndarray, np.ndarray]:
        if self._ivf is None:
            return super().search(queries, k, row_filter)
        import faiss

        mask = self.rows.mask(row_filter)
        candidates = self.rows.n if mask is None else int(mask.sum())
        k = min(k, candidates)
        if k <= 0:
            return _empty_hits(len(queries))
        params = faiss.SearchParametersIVF(nprobe=self.nprobe)  # type: ignore[call-arg]
        # Held in a local as well: SWIG does not keep the selector alive through `params` alone.
        selector = None if mask is None else faiss.IDSelectorBatch(self.rows.ids[: self.rows.n][mask])
        if selector is not None:
            params.sel = selector
        similarities, ids = self._ivf.search(np.ascontiguousarray(queries), k, params=params)  # type: ignore[attr-defined]
        # Fewer than k vectors in the probed cells come back as id -1; callers drop those.
        return similarities, ids


class _ShortListIndex(ExactIndex):
    """A cheap approximate scan for a short list of `rerank` candidates per query, re-ranked by exact
    float32 inner products: exact search is bound by reading every vector, so reading fewer bytes is what
    makes it faster, and the re-rank gives back the exact similarities and order of whatever the short
    list holds.

    The float32 rows stay (re-rank, `vectors_of`, refitting). What the scan needs from the data (sq8's
    per-dimension ranges, the binary codes' centre) is fitted to the rows present once there are
    `train_min`, and refitted whenever the buffer has doubled since, so a buffer whose embeddings drift
    (a new site) is not stuck with the first fit. Below `train_min` rows, and for filters that keep few
    rows (where gathering them exactly is as cheap), the search is exact.
    """

    def __init__(self, dim: int, rerank: int, train_min: int = 1024) -> None:
        super().__init__(dim)
        self.rerank = rerank
        self.train_min = train_min
        self._fitted_at = 0  # rows present at the last fit

    # A search's time against an exact scan of the same rows, short list and re-rank included: per kind,
    # from `expres bench memory` at 10^4 rows per buffer (docs/benchmarks.md, the quantised rows).
    scan_share = 1.0

    @property
    def quantised(self) -> bool:
        return self._fitted_at > 0

    def scan_rows(self) -> float:
        if not self.quantised:
            return super().scan_rows()
        return self.rows.n * self.scan_share

    def add(self, ids: Sequence[int], vectors: np.ndarray, metas: Sequence[RowMeta]) -> None:
        super().add(ids, vectors, metas)
        if self.rows.n >= max(self.train_min, 2 * self._fitted_at):
            self._fit()
            self._fitted_at = self.rows.n
        elif self.quantised:
            self._add_codes(ids, vectors)

    def _fit(self) -> None:
        raise NotImplementedError

    def _add_codes(self, ids: Sequence[int], vectors: np.ndarray) -> None:
        raise NotImplementedError

    def _short_lists(self, queries: np.ndarray, short: int, mask: np.ndarray | None) -> list[np.ndarray]:
        """Per query, the row positions of (up to) `short` candidates passing `mask`."""
        raise NotImplementedError

    def search(self, queries: np.ndarray, k: int, row_filter: RowFilter) -> tuple[np.ndarray, np.ndarray]:
        n = self.rows.n
        mask = self.rows.mask(row_filter)
        candidates = n if mask is None else int(mask.sum())
        k = min(k, candidates)
        if not self.quantised or k <= 0 or candidates <= max(4 * self.rerank, n // 4):
            return super().search(queries, k, row_filter)
        short = min(max(self.rerank, k), candidates)
        similarities = np.full((len(queries), k), -np.inf, dtype=np.float32)
        ids = np.full((len(queries), k), -1, dtype=np.int64)
        for query, rows in enumerate(self._short_lists(queries, short, mask)):
            exact = self._vectors[rows] @ queries[query]
            best = _top_k(exact[None, :], min(k, len(rows)))[0]
            similarities[query, : len(best)] = exact[best]
            ids[query, : len(best)] = self.rows.ids[rows[best]]
        return similarities, ids


class Sq8Index(_ShortListIndex):
    """The short list from an 8-bit scalar-quantised scan (FAISS `IndexScalarQuantizer`): a quarter of
    the bytes of float32."""

    scan_share = 2.1  # FAISS decodes each code: slower than numpy's float32 product

    kind = "sq8"

    def __init__(self, dim: int, rerank: int, train_min: int = 1024) -> None:
        super().__init__(dim, rerank, train_min)
        self._sq: Any = None  # a faiss.IndexIDMap2 once fitted (FAISS ships no type stubs)

    def _fit(self) -> None:
        import faiss

        vectors = np.ascontiguousarray(self._vectors[: self.rows.n])
        quantiser = faiss.IndexScalarQuantizer(
            self.dim, faiss.ScalarQuantizer.QT_8bit, faiss.METRIC_INNER_PRODUCT
        )
        quantiser.train(vectors)
        mapped = faiss.IndexIDMap2(quantiser)
        mapped.add_with_ids(vectors, self.rows.ids[: self.rows.n].copy())
        self._quantiser = quantiser  # the map does not own it: keep it alive beside the map
        self._sq = mapped

    def _add_codes(self, ids: Sequence[int], vectors: np.ndarray) -> None:
        self._sq.add_with_ids(np.ascontiguousarray(vectors), np.asarray(ids, dtype=np.int64))

    def remove(self, ids: Iterable[int]) -> None:
        present = [int(i) for i in ids if int(i) in self.rows.row_of]
        super().remove(present)
        if self._sq is not None and present:
            import faiss

            self._sq.remove_ids(faiss.IDSelectorBatch(np.asarray(present, dtype=np.int64)))

    def _short_lists(self, queries: np.ndarray, short: int, mask: np.ndarray | None) -> list[np.ndarray]:
        import faiss

        params = faiss.SearchParameters()
        # Held in a local as well: SWIG does not keep the selector alive through `params` alone.
        selector = None if mask is None else faiss.IDSelectorBatch(self.rows.ids[: self.rows.n][mask])
        if selector is not None:
            params.sel = selector
        _, listed = self._sq.search(np.ascontiguousarray(queries), short, params=params)
        row_of = self.rows.row_of
        return [np.asarray([row_of[int(i)] for i in row if i >= 0], dtype=np.int64) for row in listed]


class BinaryIndex(_ShortListIndex):
    """The short list from 1-bit codes: the sign of each dimension of (vector - the buffer's mean),
    compared by Hamming distance (FAISS's popcount scan, `IndexBinaryFlat`). A 1024-d embedding is 128
    bytes, 1/32 of its float32 row, so the scan reads almost nothing; the centre matters because the
    embeddings of one encoder share a large common direction, and signs of uncentred components are
    nearly constant. Clustered data needs a short list of at least a cluster's size (`expres bench
    memory` prints the recall it measured).

    The codes are a compact array aligned with the rows (the truth, moved with them on removal); the
    FAISS index is a copy for the scan, appended to as rows arrive and rebuilt from the array after a
    removal or a refit. Both happen in the writing calls (the store's write lock), so a search, which
    may run on several threads at once under the read lock, changes nothing."""

    kind = "binary"
    scan_share = 0.17  # 128-byte codes, then the default short list's float32 re-rank

    def __init__(self, dim: int, rerank: int, train_min: int = 1024) -> None:
        super().__init__(dim, rerank, train_min)
        self._bytes = -(-dim // 8)
        self._centre = np.zeros(dim, dtype=np.float32)
        self._codes = np.empty((0, self._bytes), dtype=np.uint8)
        self._flat: Any = None  # faiss.IndexBinaryFlat over codes[:n], once fitted

    def _encode(self, vectors: np.ndarray) -> np.ndarray:
        bits = np.packbits(vectors > self._centre, axis=1)  # rows x ceil(dim / 8) bytes
        return np.ascontiguousarray(bits, dtype=np.uint8)

    def _fit(self) -> None:
        n = self.rows.n
        self._centre = self._vectors[:n].mean(axis=0)
        self._codes = np.empty((len(self._vectors), self._bytes), dtype=np.uint8)
        self._codes[:n] = self._encode(self._vectors[:n])
        self._rebuild_scan()

    def _add_codes(self, ids: Sequence[int], vectors: np.ndarray) -> None:
        if len(self._codes) < len(self._vectors):
            grown = np.empty((len(self._vectors), self._bytes), dtype=np.uint8)
            kept = self.rows.n - len(ids)
            grown[:kept] = self._codes[:kept]
            self._codes = grown
        codes = self._encode(np.asarray(vectors, dtype=np.float32))
        self._codes[self.rows.n - len(ids) : self.rows.n] = codes  # appended rows are the last ones
        self._flat.add(codes)

    def _move(self, destination: int, source: int) -> None:
        super()._move(destination, source)
        if self.quantised:
            self._codes[destination] = self._codes[source]

    def remove(self, ids: Iterable[int]) -> None:
        before = self.rows.n
        super().remove(ids)
        if self.quantised and self.rows.n != before:
            # Rows moved, or only the last ones left: either way the copy no longer matches the rows.
            self._rebuild_scan()

    def _rebuild_scan(self) -> None:
        import faiss

        flat = faiss.IndexBinaryFlat(8 * self._bytes)
        flat.add(np.ascontiguousarray(self._codes[: self.rows.n]))
        self._flat = flat

    def _short_lists(self, queries: np.ndarray, short: int, mask: np.ndarray | None) -> list[np.ndarray]:
        import faiss

        flat = self._flat
        params = None
        if mask is not None:
            # Held in a local as well: SWIG does not keep the selector alive through `params` alone.
            selector = faiss.IDSelectorBitmap(np.packbits(mask, bitorder="little"))  # type: ignore[call-arg,arg-type]
            params = faiss.SearchParameters(sel=selector)  # type: ignore[call-arg]
        _, rows = flat.search(self._encode(queries), short, params=params)
        return [row[row >= 0] for row in rows]


# The short lists' default sizes: the smallest whose recall@5 against exact search stays above 0.99 with
# a margin on real frames and on the bench's clustered data (each candidate more is one float32 row read
# in the re-rank). `expres bench memory --real-episodes` prints binary's recall by short list; the
# figures are in docs/benchmarks.md, the quantised indexes.
SQ8_RERANK = 64
BINARY_RERANK = 128


def make_index(
    kind: str,
    dim: int,
    nlist: int,
    nprobe: int,
    rerank: int = SQ8_RERANK,
    binary_rerank: int = BINARY_RERANK,
) -> ExactIndex:
    if kind == "exact":
        return ExactIndex(dim)
    if kind == "ivf":
        return IvfIndex(dim, nlist, nprobe)
    if kind == "sq8":
        return Sq8Index(dim, rerank)
    if kind == "binary":
        return BinaryIndex(dim, binary_rerank)
    raise ValueError(f"index_kind: expected 'exact', 'ivf', 'sq8' or 'binary', got {kind!r}")
