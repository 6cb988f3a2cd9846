"""The store core: FIFO buffers, archive, weights, k rule, validation, durability of the index."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy.engine import make_url

from expres.services.common.exceptions import ConflictError, InvalidInputError, NotFoundError
from expres.services.memory.config import MemorySettings
from expres.services.memory.db import IN_MEMORY_URL
from expres.services.memory.index import RowFilter, RowMeta, RowSummary
from expres.services.memory.store import ExperienceStore, default_k
from tests.support.memory import DIM, basis


def test_fifo_keeps_the_newest_within_capacity_and_archives_the_rest(make_store, make_item):
    store = make_store()
    inserted = store.insert([make_item(success=True) for _ in range(3)]).ids
    second = store.insert([make_item(success=True) for _ in range(4)])
    assert second.archived_ids == inserted[:2]  # the two oldest leave the full buffer
    buffer_ids = sorted(store.indexes["success"].rows.row_of)
    assert buffer_ids == [inserted[2], *second.ids]
    archived = store.get(inserted[0])
    assert archived.placement == "archived"  # nothing is lost
    assert store.list(placement="archived").total == 2
    assert store.verify() == {}


def test_an_insert_larger_than_the_buffer_keeps_only_its_newest(make_store, make_item):
    store = make_store(failure_capacity=3)
    result = store.insert([make_item(success=False) for _ in range(5)])
    assert result.archived_ids == result.ids[:2]
    assert sorted(store.indexes["failure"].rows.row_of) == result.ids[2:]


def test_evicted_experiences_are_not_retrieved(make_store, make_item):
    store = make_store(success_capacity=2)
    old = store.insert([make_item(basis(0))]).ids[0]
    store.insert([make_item(basis(1)), make_item(basis(2))])
    found = store.search("success", np.asarray([basis(0)], dtype=np.float32), 2, RowFilter())
    assert old not in found.ids[0]


def test_archive_retention_purges_the_oldest_archived(make_store, make_item):
    store = make_store(success_capacity=1, archive_retention=2)
    ids = store.insert([make_item() for _ in range(5)]).ids
    assert [e.id for e in store.list(placement="archived").items] == ids[2:4]
    with pytest.raises(NotFoundError):
        store.get(ids[0])


def test_temporal_weights_decay_per_cycle(make_store, make_item):
    store = make_store(decay_lambda=0.1)
    store.insert([make_item(basis(0))])
    store.advance_cycle()
    store.advance_cycle()
    store.insert([make_item(basis(1))])
    found = store.search("success", np.asarray([[1, 1, 0, 0, 0, 0, 0, 0]], dtype=np.float32), 2, RowFilter())
    weights = store.weights(found.cycles[0])
    assert sorted(weights.tolist()) == pytest.approx([math.exp(-0.2), 1.0])


@pytest.mark.parametrize(
    ("size", "k"), [(0, 0), (1, 1), (9, 1), (10, 1), (20, 2), (49, 4), (50, 5), (10_000, 5)]
)
def test_default_k_is_min_5_tenth_of_buffer_at_least_1(size, k):
    assert default_k(size) == k


def test_explicit_k_is_clamped_to_the_buffer(make_store, make_item):
    store = make_store()
    store.insert([make_item() for _ in range(3)])
    found = store.search("success", np.ones((1, DIM), dtype=np.float32), 50, RowFilter())
    assert found.k == 3 and found.ids.shape == (1, 3)


def test_search_is_exact_and_filters_apply(make_store, make_item):
    store = make_store(success_capacity=100)
    rng = np.random.default_rng(0)
    vectors = rng.normal(size=(60, DIM))
    items = [make_item(v.tolist(), task="mug" if i % 2 else "bowl") for i, v in enumerate(vectors)]
    ids = np.asarray(store.insert(items).ids)
    query = rng.normal(size=(1, DIM)).astype(np.float32)
    query /= np.linalg.norm(query)
    unit = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)
    expected = ids[np.argsort(-(unit @ query[0]))[:5]]
    assert store.search("success", query, 5, RowFilter()).ids[0].tolist() == expected.tolist()
    mugs = store.search("success", query, 5, RowFilter(task="mug"))
    assert all(store.get(int(i)).task == "mug" for i in mugs.ids[0])
    assert store.search("success", query, 5, RowFilter(task="nothing")).ids.shape == (1, 0)


def test_embeddings_are_stored_unit_norm(make_store, make_item):
    store = make_store()
    stored = store.get(store.insert([make_item([3.0, 4.0, 0, 0, 0, 0, 0, 0])]).ids[0])
    assert stored.embedding[:2] == pytest.approx([0.6, 0.8])


@pytest.mark.parametrize(
    ("embedding", "message"),
    [
        ([1.0] * (DIM - 1), "expected 8 values, got 7"),
        ([0.0] * DIM, "zero vector"),
        ([float("nan")] + [1.0] * (DIM - 1), "NaN or infinite"),
        ([float("inf")] + [1.0] * (DIM - 1), "NaN or infinite"),
    ],
)
def test_bad_embeddings_are_refused_naming_the_item(make_store, make_item, embedding, message):
    store = make_store()
    good = make_item()
    with pytest.raises(InvalidInputError, match=message) as raised:
        store.insert([good, good.model_copy(update={"embedding": embedding})])
    assert raised.value.field == "items.1.embedding"
    assert store.list().total == 0  # the whole batch is refused, nothing half-stored


def test_another_encoder_is_a_conflict(make_store, make_item):
    store = make_store()
    store.insert([make_item()])
    with pytest.raises(ConflictError, match="encoder_id"):
        store.insert([make_item(encoder_id="other-encoder")])


def test_restart_rebuilds_the_index_from_sqlite(make_store, make_item):
    store = make_store(success_capacity=10, failure_capacity=10)
    ids = store.insert([make_item(success=i % 3 == 0) for i in range(12)]).ids
    store.advance_cycle()
    store.delete(ids[0])
    before = {b: sorted(store.indexes[b].rows.row_of) for b in ("success", "failure")}
    store.close()
    reopened = make_store(success_capacity=10, failure_capacity=10)
    assert {b: sorted(reopened.indexes[b].rows.row_of) for b in ("success", "failure")} == before
    assert reopened.cycle == 1 and reopened.encoder_id == "test-encoder"
    query = np.asarray([reopened.get(ids[1]).embedding], dtype=np.float32)
    assert reopened.search("failure", query, 1, RowFilter()).ids[0][0] == ids[1]


def test_a_smaller_capacity_at_restart_archives_the_oldest(make_store, make_item):
    store = make_store(success_capacity=10)
    ids = store.insert([make_item() for _ in range(6)]).ids
    store.close()
    reopened = make_store(success_capacity=4)
    assert sorted(reopened.indexes["success"].rows.row_of) == ids[2:]
    assert reopened.get(ids[0]).placement == "archived"


def test_the_store_refuses_another_dimension_or_encoder(make_store, make_item):
    make_store().insert([make_item()])
    with pytest.raises(ValueError, match="embedding_dim"):
        make_store(embedding_dim=16)
    with pytest.raises(ValueError, match="encoder_id"):
        make_store(encoder_id="something-else")


def test_float16_storage_keeps_retrieval(make_store, make_item):
    store = make_store(embedding_dtype="float16", success_capacity=50)
    rng = np.random.default_rng(3)
    ids = store.insert([make_item(rng.normal(size=DIM).tolist()) for _ in range(30)]).ids
    record = store.get(ids[7])
    assert np.linalg.norm(record.embedding) == pytest.approx(1.0, abs=1e-6)
    query = np.asarray([record.embedding], dtype=np.float32)
    assert store.search("success", query, 1, RowFilter()).ids[0][0] == ids[7]
    assert store.stats().embedding_compression_ratio == pytest.approx(224 * 224 * 3 / (DIM * 2))


def test_float16_store_answers_the_same_before_and_after_a_restart(make_store, make_item):
    settings = {"embedding_dtype": "float16", "success_capacity": 50}
    store = make_store(**settings)
    rng = np.random.default_rng(4)
    store.insert([make_item(rng.normal(size=DIM).tolist()) for _ in range(40)])
    queries = rng.normal(size=(6, DIM)).astype(np.float32)
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)
    before = store.search("success", queries, 5, RowFilter())
    store.close()
    after = make_store(**settings).search("success", queries, 5, RowFilter())
    np.testing.assert_array_equal(before.ids, after.ids)
    np.testing.assert_allclose(before.similarities, after.similarities, rtol=0, atol=1e-6)


def test_delete_by_id_and_episode(make_store, make_item):
    store = make_store()
    ids = store.insert([make_item(episode_id="a"), make_item(episode_id="a"), make_item(episode_id="b")]).ids
    store.delete(ids[2])
    with pytest.raises(NotFoundError):
        store.delete(ids[2])
    assert store.delete_episode("a") == 2
    assert store.buffer_size("success") == 0
    with pytest.raises(NotFoundError):
        store.delete_episode("a")


def test_listing_pages_through_everything_in_order(make_store, make_item):
    store = make_store(success_capacity=100)
    ids = store.insert([make_item(task="mug" if i < 7 else "can") for i in range(10)]).ids
    seen, cursor = [], None
    while True:
        page = store.list(task="mug", limit=3, cursor=cursor)
        seen += [item.id for item in page.items]
        assert page.total == 7
        if page.next_cursor is None:
            break
        cursor = page.next_cursor
    assert seen == ids[:7]
    assert store.list(limit=1).items[0].embedding is None
    with pytest.raises(InvalidInputError, match="cursor"):
        store.list(cursor="abc")


def test_cycle_advance_with_expected_value(make_store):
    store = make_store()
    assert store.advance_cycle(expected_cycle=0) == 1
    with pytest.raises(ConflictError, match="expected_cycle"):
        store.advance_cycle(expected_cycle=0)


def test_stats_report_compression(make_store, make_item):
    store = make_store()
    store.insert([make_item()])
    stats = store.stats()
    assert stats.total == 1 and stats.buffers["success"].count == 1
    # 8 float32 + 4x7 float32 actions + 3 int32 tokens + 9 float32 state
    assert stats.bytes_per_experience == 8 * 4 + 28 * 4 + 3 * 4 + 9 * 4
    assert stats.raw_bytes_per_experience == 224 * 224 * 3 + 28 * 4 + 3 * 4 + 9 * 4
    assert stats.bytes_on_disk > 0


def test_ivf_store_evicts_and_rebuilds(make_store, make_item):
    store = make_store(index_kind="ivf", ivf_nlist=2, ivf_nprobe=2, success_capacity=90)
    rng = np.random.default_rng(5)
    ids = store.insert([make_item(rng.normal(size=DIM).tolist()) for _ in range(100)]).ids
    assert store.indexes["success"].trained and store.verify() == {}
    query = np.asarray([store.get(ids[50]).embedding], dtype=np.float32)
    assert store.search("success", query, 1, RowFilter()).ids[0][0] == ids[50]
    store.close()
    reopened = make_store(index_kind="ivf", ivf_nlist=2, ivf_nprobe=2, success_capacity=90)
    assert sorted(reopened.indexes["success"].rows.row_of) == ids[10:]


@pytest.mark.parametrize("kind", ["sq8", "binary"])
def test_a_quantised_store_quantises_a_large_buffer_and_rebuilds_it_on_reopen(make_store, make_item, kind):
    store = make_store(index_kind=kind, success_capacity=1200)
    rng = np.random.default_rng(6)
    ids = store.insert([make_item(rng.normal(size=DIM).tolist()) for _ in range(1100)]).ids
    assert store.indexes["success"].quantised and store.verify() == {}
    query = np.asarray([store.get(ids[700]).embedding], dtype=np.float32)
    found = store.search("success", query, 3, RowFilter())
    assert found.ids[0][0] == ids[700] and found.similarities[0][0] == pytest.approx(1.0, abs=1e-5)
    store.close()
    reopened = make_store(index_kind=kind, success_capacity=1200)
    assert reopened.indexes["success"].kind == kind and reopened.indexes["success"].quantised
    assert reopened.search("success", query, 1, RowFilter()).ids[0][0] == ids[700]


def test_new_episodes_insert_is_written_once_under_concurrency(make_store, make_item):
    store = make_store(success_capacity=100)
    store.insert([make_item(episode_id="old")])
    with pytest.raises(ConflictError, match="'old' is already stored"):
        store.insert([make_item(episode_id="fresh"), make_item(episode_id="old")], new_episodes=True)
    assert store.buffer_size("success") == 1  # nothing of the refused insert was stored
    outcomes: list[str] = []
    gate = threading.Barrier(6)

    def write() -> None:
        gate.wait()
        try:
            store.insert([make_item(episode_id="race", step_index=i) for i in range(3)], new_episodes=True)
            outcomes.append("stored")
        except ConflictError:
            outcomes.append("conflict")

    threads = [threading.Thread(target=write) for _ in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(outcomes) == ["conflict"] * 5 + ["stored"]
    assert store.buffer_size("success") == 4
    store.insert([make_item(episode_id="race")])  # without the flag an episode may grow


@pytest.mark.sqlite_only
@pytest.mark.parametrize(("setting", "synchronous"), [(None, 2), ("NORMAL", 1)])
def test_every_store_connection_commits_durably_in_wal_mode(make_store, setting, synchronous):
    """Read back from the store's own connections: WAL, and synchronous FULL (2) by default or NORMAL (1)
    where asked (safe with WAL: a crash loses at most the last commits, never the database); never OFF."""
    store = make_store() if setting is None else make_store(sqlite_synchronous=setting)
    with store.engine.connect() as first, store.engine.connect() as second:  # two pooled connections
        for connection in (first, second):
            assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert connection.exec_driver_sql("PRAGMA synchronous").scalar() == synchronous


@pytest.mark.parametrize(
    ("call", "detail"),
    [
        (lambda store: store.delete(999), "experience 999 not found"),
        (lambda store: store.delete_episode("nope"), "episode 'nope' has no experiences"),
        (lambda store: store.get(999), "id: experience(s) [999] not found"),
        (lambda store: store.get_many([1, 999, 998]), "ids: experience(s) [999, 998] not found"),
        (
            lambda store: store.get_many([1, *range(1000, 1025)], field="anchor_ids"),
            f"anchor_ids: experience(s) {list(range(1000, 1020))} not found",  # the first 20 only
        ),
    ],
)
def test_not_found_errors_name_the_field_and_the_ids(make_store, make_item, call, detail):
    store = make_store()
    assert store.insert([make_item()]).ids == [1]
    with pytest.raises(NotFoundError) as raised:
        call(store)
    assert raised.value.detail == detail and str(raised.value) == detail


def test_get_and_get_many_embedding_defaults(make_store, make_item):
    store = make_store()
    (stored,) = store.insert([make_item(basis(2))]).ids
    assert store.get_many([stored])[0].embedding == basis(2)  # default: with the embedding
    assert store.get(stored).embedding == basis(2)
    assert store.get(stored, include_embedding=False).embedding is None
    assert store.get_many([stored], include_embedding=False)[0].embedding is None


def test_get_many_reads_every_id_across_its_900_id_chunks(make_store, make_item):
    """Ids are read 900 at a time (SQLite's bound-parameter limit); positions 900 and 1800 start chunks."""
    store = make_store()
    a, b, c = store.insert([make_item() for _ in range(3)]).ids
    wanted = [a] * 1801
    wanted[900], wanted[1800] = b, c
    assert [record.id for record in store.get_many(wanted, include_embedding=False)] == wanted


def test_summaries_of_ids_evicted_since_the_search_come_from_sqlite(make_store, make_item):
    store = make_store(success_capacity=2)
    first = store.insert([make_item(task="stack", domain="sim", episode_id="e1", step_index=3)]).ids[0]
    kept = store.insert(
        [make_item(task="push", domain="real", episode_id=f"e{i}", step_index=i) for i in (2, 4)]
    ).ids
    assert store.get(first).placement == "archived"
    summaries = store.summaries("success", [kept[1], first, kept[0], first])
    assert summaries == {
        first: RowSummary("stack", "sim", "e1", 3),
        kept[0]: RowSummary("push", "real", "e2", 2),
        kept[1]: RowSummary("push", "real", "e4", 4),
    }
    assert store.summaries("success", []) == {}
    # Deleted since the search (here, or by another replica within its lag): left out, not a 404;
    # a lookup by id still is one.
    assert store.summaries("success", [999, kept[0]]) == {kept[0]: RowSummary("push", "real", "e2", 2)}
    with pytest.raises(NotFoundError):
        store.get_many([999, kept[0]])
    assert [e.id for e in store.get_many([999, kept[0]], missing_ok=True)] == [kept[0]]


def test_stats_of_an_empty_store(make_store):
    stats = make_store().stats()
    assert (stats.encoder_id, stats.total, stats.archived, stats.cycle) == (None, 0, 0, 0)
    assert {b: (s.count, s.capacity) for b, s in stats.buffers.items()} == {
        "success": (0, 5),
        "failure": (0, 4),
    }
    assert stats.bytes_per_experience == 0.0
    assert stats.raw_bytes_per_experience == float(224 * 224 * 3)
    assert stats.compression_ratio is None
    assert stats.embedding_compression_ratio == 224 * 224 * 3 / (DIM * 4)


def test_stats_average_over_every_stored_row_archived_included(make_store, make_item):
    store = make_store(success_capacity=2)
    store.insert([make_item(), make_item(state=None), make_item(), make_item(success=False, state=None)])
    stats = store.stats()
    assert stats.encoder_id == "test-encoder"
    assert (stats.total, stats.archived) == (4, 1)
    assert {b: s.count for b, s in stats.buffers.items()} == {"success": 2, "failure": 1}
    # 8 float32 + 4x7 float32 actions + 3 int32 tokens, and 9 float32 state on two of the four rows
    labels = 28 * 4 + 3 * 4 + (2 * 9 * 4) / 4
    assert stats.bytes_per_experience == 8 * 4 + labels
    assert stats.raw_bytes_per_experience == 224 * 224 * 3 + labels
    assert stats.compression_ratio == pytest.approx((224 * 224 * 3 + labels) / (8 * 4 + labels))


def test_an_in_memory_store_has_no_bytes_on_disk(tmp_path, make_item):
    store = ExperienceStore(MemorySettings(data_dir=tmp_path, embedding_dim=DIM), IN_MEMORY_URL)
    try:
        store.insert([make_item()])
        assert store.bytes_on_disk() == 0 and store.stats().bytes_on_disk == 0
    finally:
        store.close()


def test_bytes_on_disk_is_the_database_itself(make_store, make_item, database_url):
    store = make_store()
    store.insert([make_item(basis(0), success=True)])
    if database_url is None:
        path = Path(make_url(store.url).database or "")
        files = [path, Path(f"{path}-wal"), Path(f"{path}-shm")]
        assert path.is_file()
        assert store.bytes_on_disk() == sum(f.stat().st_size for f in files if f.exists())
    else:
        with store.engine.connect() as connection:
            size = connection.exec_driver_sql("SELECT pg_database_size(current_database())").scalar_one()
        assert store.bytes_on_disk() == size > 0


def test_created_at_is_an_aware_utc_time(make_store, make_item):
    import time
    from datetime import timedelta

    store = make_store()
    before = time.time()
    record = store.get(store.insert([make_item()]).ids[0])
    assert record.created_at.utcoffset() == timedelta(0)
    assert before - 1 <= record.created_at.timestamp() <= time.time() + 1


def _listing_store(make_store, make_item):
    """Cycle 0: mug successes 0, 1 and mug failure 2; cycle 1: can success 3, mug failure 4, can success 5
    (positions in `ids`); the two can successes push both mug successes into the archive."""
    store = make_store(success_capacity=2, failure_capacity=4)
    ids = store.insert(
        [make_item(task="mug"), make_item(task="mug"), make_item(task="mug", success=False)]
    ).ids
    store.advance_cycle()
    ids += store.insert(
        [make_item(task="can"), make_item(task="mug", success=False), make_item(task="can")]
    ).ids
    return store, ids


@pytest.mark.parametrize(
    ("filters", "positions"),
    [
        ({}, [0, 1, 2, 3, 4, 5]),
        ({"placement": "success"}, [3, 5]),
        ({"placement": "failure"}, [2, 4]),
        ({"placement": "archived"}, [0, 1]),
        ({"success": True}, [0, 1, 3, 5]),
        ({"task": "mug", "placement": "success"}, []),
        ({"task": "mug", "placement": "failure"}, [2, 4]),
        ({"task": "can", "placement": "success"}, [3, 5]),
        ({"min_cycle": 1, "placement": "failure"}, [4]),
        ({"min_cycle": 1}, [3, 4, 5]),
        ({"min_cycle": 0}, [0, 1, 2, 3, 4, 5]),
        ({"cycle": 0, "task": "mug"}, [0, 1, 2]),
    ],
)
def test_listing_filters_combine(make_store, make_item, filters, positions):
    store, ids = _listing_store(make_store, make_item)
    page = store.list(**filters)
    assert [item.id for item in page.items] == [ids[p] for p in positions]
    assert page.total == len(positions) and page.next_cursor is None


def test_listing_pages_hold_100_by_default(make_store, make_item):
    store = make_store(success_capacity=200)
    ids = store.insert([make_item() for _ in range(101)]).ids
    page = store.list()
    assert [item.id for item in page.items] == ids[:100] and page.next_cursor == str(ids[99])
    assert [item.id for item in store.list(cursor=page.next_cursor).items] == ids[100:]


def test_search_and_candidates_give_integer_cycles_even_without_hits(make_store, make_item):
    store = make_store()
    store.insert([make_item()])
    nothing = RowFilter(task="nothing")
    found = store.search("success", np.ones((2, DIM), dtype=np.float32), 3, nothing)
    assert found.ids.shape == found.cycles.shape == (2, 0) and found.cycles.dtype == np.int64
    ids, cycles = store.candidates("failure", RowFilter())
    assert ids.size == cycles.size == 0 and cycles.dtype == np.int64


def test_ivf_padding_of_unprobed_hits_is_dropped_with_cycle_0(make_store, make_item):
    """IVF probing one of two cells returns fewer than k hits: FAISS pads with id -1, whose cycle reads
    0, and retrieval reports only the real hits."""
    from expres.schemas.memory import RetrieveRequest
    from expres.services.memory.retrieval import retrieve
    from tests.support.memory import ENCODER

    store = make_store(index_kind="ivf", ivf_nlist=2, ivf_nprobe=1, success_capacity=100)
    rng = np.random.default_rng(6)
    near = [(np.asarray(basis(0)) + 0.05 * rng.normal(size=DIM)).tolist() for _ in range(40)]
    far = [(-np.asarray(basis(0)) + 0.05 * rng.normal(size=DIM)).tolist() for _ in range(40)]
    store.advance_cycle()
    ids = store.insert([make_item(v) for v in near + far]).ids
    assert store.indexes["success"].trained
    found = store.search("success", np.asarray([basis(0)], dtype=np.float32), 80, RowFilter())
    padded = found.ids[0] < 0
    assert found.k == 80 and padded.sum() == 40 and set(found.ids[0][~padded].tolist()) == set(ids[:40])
    assert found.cycles[0][padded].tolist() == [0] * 40 and found.cycles[0][~padded].tolist() == [1] * 40
    hits = retrieve(store, RetrieveRequest(queries=[basis(0)], encoder_id=ENCODER, k=80, buffers=["success"]))
    success = hits.results[0].success
    assert success is not None and {h.id for h in success.hits} == set(ids[:40])
    assert sum(h.probability for h in success.hits) == pytest.approx(1.0)


@pytest.mark.parametrize("cursor", ["abc", "-1", "1.5", "²", str(2**63)])
def test_a_bad_cursor_is_refused_naming_it(make_store, cursor):
    with pytest.raises(InvalidInputError) as raised:
        make_store().list(cursor=cursor)
    assert raised.value.field == "cursor"
    assert raised.value.message == "expected the next_cursor of a previous page"


def test_the_largest_cursor_is_an_empty_last_page(make_store, make_item):
    store = make_store()
    store.insert([make_item()])
    page = store.list(cursor=str(2**63 - 1))
    assert page.items == [] and page.next_cursor is None and page.total == 1


@pytest.mark.parametrize(
    ("limit", "pages"), [(5, [[0, 1, 2, 3, 4], [5]]), (6, [[0, 1, 2, 3, 4, 5]]), (3, [[0, 1, 2], [3, 4, 5]])]
)
def test_a_listing_ends_exactly_at_its_last_item(make_store, make_item, limit, pages):
    store = make_store(success_capacity=10)
    ids = store.insert([make_item() for _ in range(6)]).ids
    seen, cursor = [], None
    for expected in pages:
        page = store.list(limit=limit, cursor=cursor)
        seen.append([item.id for item in page.items])
        assert seen[-1] == [ids[p] for p in expected]
        cursor = page.next_cursor
        assert cursor == (str(seen[-1][-1]) if expected is not pages[-1] else None)


def test_an_unfiltered_listing_builds_no_deprecated_query(make_store, make_item):
    """No filter means no WHERE clause (an empty `and_()` is deprecated in SQLAlchemy 2 and will fail)."""
    import warnings

    store = make_store()
    ids = store.insert([make_item(), make_item()]).ids
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        page = store.list(limit=1)
    assert [item.id for item in page.items] == ids[:1] and page.total == 2


def test_one_request_uses_one_encoder(make_store, make_item):
    store = make_store()
    items = [make_item(encoder_id="enc-b"), make_item(encoder_id="enc-a"), make_item(encoder_id="enc-b")]
    with pytest.raises(InvalidInputError) as raised:
        store.insert(items)
    assert raised.value.field == "items.encoder_id"
    assert raised.value.message == "one request must use one encoder; got ['enc-a', 'enc-b']"
    assert store.list().total == 0 and store.encoder_id is None


def test_archive_retention_purges_the_oldest_archived_of_either_buffer(make_store, make_item):
    store = make_store(success_capacity=1, failure_capacity=1, archive_retention=2)
    ids = store.insert(
        [make_item(success=s) for s in (True, False, True, False, True, False)]
    ).ids  # archives 0, 1, 2, 3; keeps the newest two of them
    assert [e.id for e in store.list(placement="archived").items] == ids[2:4]
    ids += store.insert([make_item(success=False)]).ids  # archives 5: purges 2
    assert [e.id for e in store.list(placement="archived").items] == [ids[3], ids[5]]


def test_the_store_refusals_at_open_say_what_and_where(make_store, make_item, tmp_path, database_url):
    make_store(encoder_id="test-encoder").insert([make_item()])
    # The file on SQLite; on PostgreSQL the URL (these tests' has no password to hide).
    path = database_url or tmp_path / "memory" / "memory.sqlite3"
    with pytest.raises(ValueError) as raised:
        make_store(embedding_dim=16)
    assert str(raised.value) == (
        f"embedding_dim: the store at {path} holds 8-dimensional embeddings but EXPRES_EMBEDDING_DIM is 16; "
        "use another data directory for another encoder"
    )
    with pytest.raises(ValueError) as raised:
        make_store(encoder_id="something-else")
    assert str(raised.value) == (
        f"encoder_id: the store at {path} holds embeddings of encoder 'test-encoder' but EXPRES_ENCODER_ID is "
        "'something-else'; embedding spaces cannot be mixed"
    )


def test_a_configured_encoder_binds_a_new_store(make_store, make_item):
    store = make_store(encoder_id="test-encoder")
    assert store.encoder_id == "test-encoder"  # before any insert
    with pytest.raises(
        ConflictError, match="^items.encoder_id: this store holds embeddings of encoder 'test-"
    ):
        store.insert([make_item(encoder_id="other-encoder")])
    store.close()
    assert make_store().encoder_id == "test-encoder"  # persisted, also for a reopening without the setting


def test_verify_reports_each_buffer_out_of_step(make_store, make_item):
    store = make_store()
    ids = store.insert([make_item(success=True) for _ in range(3)] + [make_item(success=False)]).ids
    assert store.verify() == {}
    store.indexes["success"].remove([ids[0]])
    assert store.verify() == {"success": "3 rows in the database, 2 in the index, 1 differ"}
    store.indexes["failure"].remove([ids[3]])
    store.indexes["failure"].add(
        [ids[0]], np.ones((1, DIM), dtype=np.float32), [RowMeta("t", "d", "policy", "e", 0)]
    )
    assert store.verify() == {
        "success": "3 rows in the database, 2 in the index, 1 differ",
        "failure": "1 rows in the database, 1 in the index, 2 differ",
    }


def test_an_empty_insert_is_refused(make_store):
    with pytest.raises(InvalidInputError) as raised:
        make_store().insert([])
    assert (raised.value.field, raised.value.message) == ("items", "expected at least one experience")


def test_insert_reports_ids_evictions_and_the_cycle(make_store, make_item):
    store = make_store(success_capacity=2)
    store.advance_cycle()
    store.advance_cycle()
    first = store.insert([make_item(), make_item(success=False)])
    assert (first.ids, first.archived_ids, first.cycle) == ([1, 2], [], 2)
    second = store.insert([make_item(), make_item()])
    assert (second.ids, second.archived_ids, second.cycle) == ([3, 4], [1], 2)
    assert [store.get(i).cycle for i in (1, 2, 3, 4)] == [2, 2, 2, 2]


def test_restart_keeps_every_label_filters_and_weights_look_at(make_store, make_item):
    settings = {"success_capacity": 20, "failure_capacity": 20, "decay_lambda": 0.5}
    store = make_store(**settings)
    store.insert([make_item(basis(0), task="a", domain="x", source="demonstration", episode_id="e0")])
    store.advance_cycle()
    store.insert([make_item(basis(0), task="b", domain="y", source="policy", episode_id="e1", step_index=7)])
    query = np.asarray([basis(0)], dtype=np.float32)
    filters = [
        RowFilter(task="a"),
        RowFilter(domain="y"),
        RowFilter(source="demonstration"),
        RowFilter(since_cycle=1),
        RowFilter(before_cycle=1),
        RowFilter(exclude_episode_ids=frozenset({"e0"})),
    ]

    def answers(current):
        found = [current.search("success", query, 5, f) for f in filters]
        return [
            (r.ids[0].tolist(), r.cycles[0].tolist(), current.weights(r.cycles[0]).tolist()) for r in found
        ]

    before = answers(store)
    assert [ids for ids, _, _ in before] == [[1], [2], [1], [2], [1], [2]]
    assert before[0][2] == pytest.approx([math.exp(-0.5)])
    store.close()
    reopened = make_store(**settings)
    assert answers(reopened) == before
    assert reopened.summaries("success", [2]) == {2: RowSummary("b", "y", "e1", 7)}


def test_archiving_records_when_in_the_database(make_store, make_item):
    """`archived_at` (unix seconds) is written when a row leaves its buffer, at insert or at a restart with a
    smaller capacity; rows still in a buffer have none."""
    import time

    from sqlalchemy import select

    from expres.services.memory.db import experiences

    def archived_at(current):
        with current.engine.connect() as connection:
            rows = connection.execute(
                select(experiences.c.id, experiences.c.archived_at).order_by(experiences.c.id)
            )
            return {row.id: row.archived_at for row in rows}

    store = make_store(success_capacity=3)
    start = time.time()
    ids = store.insert([make_item() for _ in range(4)]).ids
    stamps = archived_at(store)
    assert stamps[ids[0]] is not None and start <= stamps[ids[0]] <= time.time()
    assert [stamps[i] for i in ids[1:]] == [None, None, None]
    store.close()
    restart = time.time()
    reopened = make_store(success_capacity=2)
    stamps = archived_at(reopened)
    assert stamps[ids[1]] is not None and restart <= stamps[ids[1]] <= time.time()
    assert stamps[ids[0]] < restart and [stamps[i] for i in ids[2:]] == [None, None]


def test_a_rebuild_out_of_step_with_the_database_refuses_to_start(make_store, make_item, monkeypatch):
    make_store().insert([make_item()])
    monkeypatch.setattr(
        ExperienceStore,
        "_verify",
        lambda self, connection: {"success": "1 rows in the database, 0 in the index"},
    )
    with pytest.raises(RuntimeError) as raised:
        make_store()
    assert str(raised.value) == (
        "index out of step with the database after rebuild: "
        "{'success': '1 rows in the database, 0 in the index'}"
    )


def test_updating_one_meta_fact_leaves_the_others(make_store, make_item):
    """The cycle counter and a configured encoder are rewritten in place; the other facts stay as they were."""
    from sqlalchemy import select

    from expres.services.memory.db import store_meta

    store = make_store(encoder_id="test-encoder")
    store.insert([make_item()])
    for _ in range(3):
        store.advance_cycle()  # the first inserts the counter, the next two update it
    store.close()
    for settings in ({"encoder_id": "test-encoder"}, {}):  # reopening with the setting rewrites it
        reopened = make_store(**settings)
        assert (reopened.cycle, reopened.encoder_id, reopened.dim) == (3, "test-encoder", DIM)
        with reopened.engine.connect() as connection:
            meta = {row.key: row.value for row in connection.execute(select(store_meta))}
        assert {k: meta[k] for k in ("embedding_dim", "encoder_id", "cycle")} == {
            "embedding_dim": str(DIM),
            "encoder_id": "test-encoder",
            "cycle": "3",
        }
        reopened.close()
