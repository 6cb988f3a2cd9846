"""Sampling probabilities, the sampling distribution, batch construction and its ablation switches."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from expres.schemas.memory import BatchRequest, RetrievalFilters, RetrieveRequest
from expres.services.common.exceptions import ConflictError, InvalidInputError, NotFoundError
from expres.services.memory.retrieval import build_batches, draw, retrieve, sampling_probabilities
from tests.support.memory import DIM, ENCODER, basis


def test_probabilities_follow_similarity_times_weight():
    p = sampling_probabilities(np.asarray([0.9, 0.5, 0.2]), np.asarray([1.0, 1.0, 0.5]))
    expected = np.asarray([0.9, 0.5, 0.1]) / 1.5
    assert p == pytest.approx(expected)


def test_non_positive_similarities_get_zero_and_all_non_positive_fall_back_to_weights():
    p = sampling_probabilities(np.asarray([0.5, -0.3, 0.0]), np.ones(3))
    assert p.tolist() == [1.0, 0.0, 0.0]
    fallback = sampling_probabilities(np.asarray([-0.5, -0.1]), np.asarray([1.0, 3.0]))
    assert fallback == pytest.approx([0.25, 0.75])


def test_draw_frequencies_match_probabilities():
    # A chi-square goodness-of-fit test at a fixed seed: 20,000 single draws from 4 candidates.
    p = np.asarray([0.5, 0.3, 0.15, 0.05])
    rng = np.random.default_rng(7)
    counts = np.bincount([draw(rng, p, 1)[0] for _ in range(20_000)], minlength=4)
    expected = p * 20_000
    chi_square = float(((counts - expected) ** 2 / expected).sum())
    assert chi_square < 16.27  # 99.9% quantile with 3 degrees of freedom


def test_draw_without_replacement_then_fills_with_replacement():
    rng = np.random.default_rng(0)
    assert sorted(draw(rng, np.asarray([0.2, 0.3, 0.5]), 3).tolist()) == [0, 1, 2]
    short = draw(rng, np.asarray([0.6, 0.4, 0.0]), 3)
    assert len(short) == 3 and set(short.tolist()) == {0, 1}  # the zero-probability one never drawn
    assert draw(rng, np.empty(0), 3).size == 0


def _fill(store, make_item, successes=20, failures=20, **labels):
    rng = np.random.default_rng(11)
    s = store.insert(
        [make_item(rng.normal(size=DIM).tolist(), success=True, **labels) for _ in range(successes)]
    )
    f = store.insert(
        [make_item(rng.normal(size=DIM).tolist(), success=False, **labels) for _ in range(failures)]
    )
    return s.ids, f.ids


def test_retrieve_returns_k_hits_per_buffer_with_probabilities(make_store, make_item):
    store = make_store(success_capacity=50, failure_capacity=50)
    _fill(store, make_item)
    response = retrieve(store, RetrieveRequest(queries=[basis(0), basis(1)], encoder_id=ENCODER))
    assert len(response.results) == 2
    hits = response.results[0].success
    assert hits.k == 2 and hits.size == 20  # min(5, 20 // 10)
    assert [h.similarity for h in hits.hits] == sorted((h.similarity for h in hits.hits), reverse=True)
    assert sum(h.probability for h in hits.hits) == pytest.approx(1.0)
    only_failures = retrieve(
        store,
        RetrieveRequest(
            queries=[basis(0)], encoder_id=ENCODER, buffers=["failure"], k=3, include_records=True
        ),
    )
    assert only_failures.results[0].success is None
    assert all(h.record is not None and not h.record.success for h in only_failures.results[0].failure.hits)


def test_retrieve_refuses_another_encoder_and_bad_queries(make_store, make_item):
    store = make_store()
    _fill(store, make_item, 2, 2)
    with pytest.raises(ConflictError):
        retrieve(store, RetrieveRequest(queries=[basis(0)], encoder_id="other"))
    with pytest.raises(InvalidInputError) as raised:
        retrieve(store, RetrieveRequest(queries=[basis(0), [0.0] * DIM], encoder_id=ENCODER))
    assert raised.value.field == "queries.1"


def test_batches_hold_anchor_three_successes_two_failures(make_store, make_item):
    store = make_store(success_capacity=50, failure_capacity=50)
    successes, _ = _fill(store, make_item)
    response = build_batches(store, BatchRequest(encoder_id=ENCODER, anchor_ids=successes[:2], k=5, seed=3))
    assert len(response.batches) == 2
    batch = response.batches[0]
    assert batch.anchor.id == successes[0]
    assert len(batch.successes) == 3 and len(batch.failures) == 2
    assert all(s.record.success for s in batch.successes) and not any(
        f.record.success for f in batch.failures
    )
    assert successes[0] not in [s.record.id for s in batch.successes]  # never its own neighbour
    assert len({s.record.id for s in batch.successes}) == 3  # k >= n: without replacement
    assert batch.successes[0].record.embedding is not None and batch.successes[0].record.action_chunk


def test_batches_are_deterministic_given_a_seed(make_store, make_item):
    store = make_store(success_capacity=50, failure_capacity=50)
    successes, _ = _fill(store, make_item)

    def ids(seed):
        response = build_batches(
            store, BatchRequest(encoder_id=ENCODER, anchor_ids=successes[:4], k=8, seed=seed)
        )
        return [[s.record.id for s in b.successes + b.failures] for b in response.batches]

    assert ids(5) == ids(5)
    assert any(ids(5) != ids(seed) for seed in range(6, 12))


def test_retrieval_draws_only_from_the_top_k(make_store, make_item):
    store = make_store(success_capacity=50, failure_capacity=50)
    _fill(store, make_item)
    anchor = {
        "embedding": basis(0),
        "instruction": "x",
        "instruction_tokens": [],
        "task": "mug",
        "domain": "target",
        "episode_id": "new",
        "step_index": 0,
        "action_chunk": [[0.0] * 7],
        "success": True,
    }
    top = retrieve(store, RetrieveRequest(queries=[basis(0)], encoder_id=ENCODER, k=4, buffers=["success"]))
    allowed = {h.id for h in top.results[0].success.hits}
    for seed in range(20):
        batch = build_batches(
            store, BatchRequest(encoder_id=ENCODER, anchors=[anchor], k=4, seed=seed)
        ).batches[0]
        assert batch.anchor is None
        assert {s.record.id for s in batch.successes} <= allowed


def _inline_anchor(embedding, **labels):
    return {
        "embedding": embedding,
        "instruction": "x",
        "instruction_tokens": [],
        "task": "mug",
        "domain": "target",
        "episode_id": "query",
        "step_index": 0,
        "action_chunk": [[0.0] * 7],
        "success": True,
        **labels,
    }


def test_retrieve_and_batches_weigh_hits_by_recency(make_store, make_item):
    """p_i = sim_i * w_i / sum_j sim_j * w_j with w = exp(-lambda * age in cycles): of two hits equally
    similar to the query, the one three cycles old has weight e^-0.3 and the lower probability, in the
    hits of /v1/retrieve and in the draws of /v1/batches alike."""
    store = make_store(success_capacity=50, failure_capacity=50, decay_lambda=0.1)
    old = store.insert(
        [make_item(basis(0), episode_id="old"), make_item(basis(0), episode_id="old", success=False)]
    ).ids
    for _ in range(3):
        store.advance_cycle()
    new = store.insert(
        [make_item(basis(0), episode_id="new"), make_item(basis(0), episode_id="new", success=False)]
    ).ids
    w_old = float(np.exp(-0.3))
    weight = {old[0]: w_old, old[1]: w_old, new[0]: 1.0, new[1]: 1.0}
    probability = {i: w / (1.0 + w_old) for i, w in weight.items()}
    (result,) = retrieve(store, RetrieveRequest(queries=[basis(0)], encoder_id=ENCODER, k=2)).results
    for hits in (result.success.hits, result.failure.hits):
        assert len(hits) == 2 and all(h.similarity == pytest.approx(1.0) for h in hits)
        assert {h.id: h.weight for h in hits} == pytest.approx({h.id: weight[h.id] for h in hits})
        assert {h.id: h.probability for h in hits} == pytest.approx({h.id: probability[h.id] for h in hits})
    request = BatchRequest(
        encoder_id=ENCODER, anchors=[_inline_anchor(basis(0))], k=2, n_success=2, n_failure=2, seed=0
    )
    (batch,) = build_batches(store, request).batches
    for drawn in (batch.successes, batch.failures):
        ids = [d.record.id for d in drawn]
        assert len(set(ids)) == 2  # both hits, without replacement
        assert {d.record.id: d.weight for d in drawn} == pytest.approx({i: weight[i] for i in ids})
        assert {d.record.id: d.probability for d in drawn} == pytest.approx({i: probability[i] for i in ids})


def test_default_k_counts_only_what_the_request_may_draw(make_store, make_item):
    """k = min(5, |B|/10) with B the filtered buffer: 20 successes of the anchor's task outside its own
    episode give k = 2, although the buffer holds 131 (k = 5) and the task 31 (k = 3)."""
    store = make_store(success_capacity=200, failure_capacity=10)
    store.insert([make_item(basis(0), task="push", episode_id="push") for _ in range(100)])
    own = store.insert([make_item(basis(0), task="stack", episode_id="own") for _ in range(11)]).ids
    # Episode "other": similarity to basis(0) falls with i, so its top-2 are its first two.
    other = store.insert(
        [
            make_item([1.0, 0.05 * (i + 1)] + [0.0] * (DIM - 2), task="stack", episode_id="other")
            for i in range(20)
        ]
    ).ids

    def hits(**filters):
        request = RetrieveRequest(
            queries=[basis(0)], encoder_id=ENCODER, buffers=["success"], filters=RetrievalFilters(**filters)
        )
        return retrieve(store, request).results[0].success

    assert (hits().k, hits().size) == (5, 131)
    assert (hits(task="stack").k, hits(task="stack").size) == (3, 31)
    narrowed = hits(task="stack", exclude_episode_ids=["own"])
    assert (narrowed.k, narrowed.size) == (2, 20) and [h.id for h in narrowed.hits] == other[:2]
    request = BatchRequest(
        encoder_id=ENCODER,
        anchor_ids=[own[0]],
        n_success=3,
        n_failure=0,
        same_task=True,
        exclude_same_episode=True,
    )
    for seed in range(5):
        (batch,) = build_batches(store, request.model_copy(update={"seed": seed})).batches
        assert {s.record.id for s in batch.successes} == set(other[:2])  # 3 draws from the top-2


def test_retrieval_off_samples_uniformly_from_the_whole_buffer(make_store, make_item):
    store = make_store(success_capacity=50, failure_capacity=50)
    successes, _ = _fill(store, make_item)
    seen = set()
    for seed in range(60):
        request = BatchRequest(encoder_id=ENCODER, anchor_ids=[successes[0]], k=2, retrieval=False, seed=seed)
        batch = build_batches(store, request).batches[0]
        assert all(s.similarity is None and s.probability == pytest.approx(1 / 19) for s in batch.successes)
        seen |= {s.record.id for s in batch.successes}
    assert len(seen) > 15  # far beyond the top-2 that retrieval would allow


def test_replay_off_draws_only_the_current_cycle(make_store, make_item):
    store = make_store(success_capacity=50, failure_capacity=50)
    old_successes, _ = _fill(store, make_item)
    store.advance_cycle()
    new_successes, new_failures = _fill(store, make_item, 6, 6)
    for seed in range(10):
        request = BatchRequest(
            encoder_id=ENCODER, anchor_ids=[new_successes[0]], replay=False, k=5, seed=seed
        )
        batch = build_batches(store, request).batches[0]
        assert {s.record.id for s in batch.successes} <= set(new_successes)
        assert {f.record.id for f in batch.failures} <= set(new_failures)
        assert all(s.record.cycle == 1 for s in batch.successes + batch.failures)
    # A job whose data spans cycles 1 and 2 (a site's accumulated rounds): -E draws from both, never 0.
    store.advance_cycle()
    newest, _ = _fill(store, make_item, 6, 6)
    since = BatchRequest(
        encoder_id=ENCODER, anchor_ids=[newest[0]], replay=False, replay_cycle=1, k=30, n_success=30, seed=0
    )
    drawn = {s.record.id for s in build_batches(store, since).batches[0].successes}
    assert drawn & set(new_successes) and drawn & set(newest) and not drawn & set(old_successes)


def test_replayed_successes_come_uniformly_from_earlier_cycles(make_store, make_item):
    store = make_store(success_capacity=100, failure_capacity=50)
    old_successes, _ = _fill(store, make_item, 12, 2, episode_id="old")
    held = store.insert([make_item(episode_id="held-out") for _ in range(4)]).ids
    store.advance_cycle()
    new_successes, _ = _fill(store, make_item, 6, 6, episode_id="new")
    request = BatchRequest(
        encoder_id=ENCODER,
        anchor_ids=new_successes[:3],
        n_replay=4,
        k=3,
        replay_cycle=1,
        filters=RetrievalFilters(exclude_episode_ids=["held-out"]),
        seed=5,
    )
    seen: set[int] = set()
    for batch in build_batches(store, request).batches:
        assert len(batch.replayed) == 4 and all(r.similarity is None for r in batch.replayed)
        assert {r.record.id for r in batch.replayed} <= set(old_successes)  # earlier, not held out
        assert all(r.probability == pytest.approx(1 / 12) for r in batch.replayed)
        seen |= {r.record.id for r in batch.replayed}
    assert not seen & set(held)
    # -E (replay off) replays nothing, and n_replay = 0 is the paper's batch
    assert all(
        not b.replayed for b in build_batches(store, request.model_copy(update={"replay": False})).batches
    )
    assert all(
        not b.replayed for b in build_batches(store, request.model_copy(update={"n_replay": 0})).batches
    )


def test_same_task_retrieves_only_the_anchors_task(make_store, make_item):
    store = make_store(success_capacity=50, failure_capacity=50)
    mine = store.insert([make_item(basis(0), task="stack") for _ in range(3)]).ids
    store.insert([make_item(basis(0), task="push") for _ in range(6)])  # closer in number, other task
    store.insert([make_item(basis(0), task="stack", success=False) for _ in range(2)])
    store.insert([make_item(basis(0), task="push", success=False) for _ in range(4)])
    request = BatchRequest(encoder_id=ENCODER, anchor_ids=[mine[0]], k=5, same_task=True, seed=0)
    batch = build_batches(store, request).batches[0]
    assert {s.record.task for s in batch.successes + batch.failures} == {"stack"}
    anywhere = build_batches(store, request.model_copy(update={"same_task": False})).batches[0]
    assert "push" in {s.record.task for s in anywhere.successes + anywhere.failures}
    # a task filter that contradicts the anchor's task leaves nothing to draw
    other = request.model_copy(update={"filters": RetrievalFilters(task="push")})
    contradicted = build_batches(store, other).batches[0]
    assert contradicted.successes == [] and contradicted.failures == []


def test_exclude_same_episode(make_store, make_item):
    store = make_store(success_capacity=50)
    first = store.insert([make_item(basis(0), episode_id="a"), make_item(basis(0), episode_id="a")]).ids
    store.insert([make_item(basis(1), episode_id="b")])
    request = BatchRequest(
        encoder_id=ENCODER, anchor_ids=[first[0]], n_failure=0, exclude_same_episode=True, seed=0
    )
    batch = build_batches(store, request).batches[0]
    assert {s.record.episode_id for s in batch.successes} == {"b"}


@pytest.mark.parametrize("exclude_same_episode", [True, False])
def test_anchors_searched_together_draw_from_their_own_top_k(make_store, make_item, exclude_same_episode):
    """Anchors sharing a filter are searched as one matrix; each must still see only its own top-k."""
    store = make_store(success_capacity=80, failure_capacity=80)
    rng = np.random.default_rng(3)
    anchor_ids = []
    for episode in ("a", "b", "c"):
        items = [make_item(rng.normal(size=DIM).tolist(), episode_id=episode, step_index=i) for i in range(8)]
        anchor_ids += store.insert(items).ids[:3]
    _fill(store, make_item)
    request = BatchRequest(
        encoder_id=ENCODER,
        anchor_ids=anchor_ids,
        k=6,
        n_success=4,
        n_failure=0,
        seed=1,
        exclude_same_episode=exclude_same_episode,
    )
    batches = build_batches(store, request).batches
    for anchor_id, batch in zip(anchor_ids, batches, strict=True):
        anchor = batch.anchor
        assert anchor is not None and anchor.id == anchor_id
        filters = RetrievalFilters(
            exclude_ids=[anchor_id], exclude_episode_ids=[anchor.episode_id] if exclude_same_episode else []
        )
        top = (
            retrieve(
                store,
                RetrieveRequest(
                    queries=[anchor.embedding], encoder_id=ENCODER, k=6, buffers=["success"], filters=filters
                ),
            )
            .results[0]
            .success.hits
        )
        drawn = {s.record.id for s in batch.successes}
        assert len(batch.successes) == 4 and drawn <= {hit.id for hit in top}
        assert anchor_id not in drawn


def test_batch_errors_name_the_field(make_store, make_item):
    store = make_store()
    _fill(store, make_item, 2, 2)
    with pytest.raises(InvalidInputError, match="anchor_ids"):
        build_batches(store, BatchRequest(encoder_id=ENCODER))
    with pytest.raises(NotFoundError, match="anchor_ids"):
        build_batches(store, BatchRequest(encoder_id=ENCODER, anchor_ids=[999]))


def test_empty_buffer_gives_empty_samples(make_store, make_item):
    store = make_store()
    ids = store.insert([make_item(success=True)]).ids
    batch = build_batches(store, BatchRequest(encoder_id=ENCODER, anchor_ids=ids, seed=0)).batches[0]
    assert batch.successes == [] and batch.failures == []


def test_hit_summaries_match_the_stored_records_before_and_after_a_restart(make_store, make_item):
    settings = {"success_capacity": 50, "failure_capacity": 50}
    store = make_store(**settings)
    rng = np.random.default_rng(5)
    items = [
        make_item(
            rng.normal(size=DIM).tolist(),
            task=f"t{i % 3}",
            domain=f"d{i % 2}",
            episode_id=f"e{i}",
            step_index=i,
        )
        for i in range(12)
    ]
    store.insert(items)
    request = RetrieveRequest(queries=[items[4].embedding], encoder_id=ENCODER, k=5, buffers=["success"])

    def hits(current):
        return [
            (h.id, h.task, h.domain, h.episode_id, h.step_index)
            for h in retrieve(current, request).results[0].success.hits
        ]

    before = hits(store)
    for experience_id, task, domain, episode_id, step_index in before:
        record = store.get(experience_id)
        assert (record.task, record.domain, record.episode_id, record.step_index) == (
            task,
            domain,
            episode_id,
            step_index,
        )
    assert before[0][3:] == ("e4", 4)
    store.close()
    assert hits(make_store(**settings)) == before


def test_retrieve_returns_records_only_when_asked(make_store, make_item):
    store = make_store()
    _fill(store, make_item, 3, 3)
    request = RetrieveRequest(queries=[basis(0)], encoder_id=ENCODER, k=2)
    (plain,) = retrieve(store, request).results
    assert [h.record for h in plain.success.hits + plain.failure.hits] == [None] * 4
    (full,) = retrieve(store, request.model_copy(update={"include_records": True})).results
    assert all(h.record is not None and h.record.id == h.id for h in full.success.hits + full.failure.hits)


def _corrupt_encoder(store, experience_id, encoder_id):
    """A row written under another encoder (an old database): only a direct SQL write can make one."""
    from sqlalchemy import update

    from expres.services.memory.db import experiences

    with store.engine.begin() as connection:
        connection.execute(
            update(experiences).where(experiences.c.id == experience_id).values(encoder_id=encoder_id)
        )


@pytest.mark.parametrize(
    ("case", "error", "field", "message"),
    [
        ("no anchors", InvalidInputError, "anchor_ids", "give at least one anchor (anchor_ids or anchors)"),
        ("unknown anchor", NotFoundError, None, "anchor_ids: experience(s) [999] not found"),
        (
            "other encoder",
            ConflictError,
            None,
            "encoder_id: this store holds embeddings of encoder 'test-encoder', got 'other'; "
            "embedding spaces of different encoders cannot be mixed",
        ),
        ("stored anchor of another encoder", InvalidInputError, "anchor_ids.1", "encoded by 'legacy'"),
        ("zero inline anchor", InvalidInputError, "anchors.1.embedding", "is a zero vector"),
        ("short inline anchor", InvalidInputError, "anchors.0.embedding", "expected 8 values, got 3"),
    ],
)
def test_batch_errors_name_the_field_and_the_cause(make_store, make_item, case, error, field, message):
    store = make_store()
    ids, _ = _fill(store, make_item, 2, 2)
    request = {
        "no anchors": {},
        "unknown anchor": {"anchor_ids": [ids[0], 999]},
        "other encoder": {"anchor_ids": ids[:1], "encoder_id": "other"},
        "stored anchor of another encoder": {"anchor_ids": ids},
        "zero inline anchor": {"anchors": [_inline_anchor(basis(0)), _inline_anchor([0.0] * DIM)]},
        "short inline anchor": {"anchors": [_inline_anchor([1.0, 0.0, 0.0])]},
    }[case]
    if case == "stored anchor of another encoder":
        _corrupt_encoder(store, ids[1], "legacy")
    with pytest.raises(error) as raised:
        build_batches(store, BatchRequest(**{"encoder_id": ENCODER, "seed": 0, **request}))
    if field is None:
        assert raised.value.detail == message
    else:
        assert raised.value.field == field
        assert raised.value.message.startswith(message)
        assert raised.value.detail.startswith(f"{field}: {message}")


@pytest.mark.parametrize(
    ("queries", "encoder_id", "error", "detail"),
    [
        (
            [basis(0)],
            "other",
            ConflictError,
            "encoder_id: this store holds embeddings of encoder 'test-encoder', got 'other'; "
            "embedding spaces of different encoders cannot be mixed",
        ),
        ([basis(0), [0.0] * DIM], ENCODER, InvalidInputError, "queries.1: is a zero vector"),
        ([[1.0] * 3], ENCODER, InvalidInputError, "queries.0: expected 8 values, got 3"),
    ],
)
def test_retrieve_errors_name_the_field_and_the_cause(
    make_store, make_item, queries, encoder_id, error, detail
):
    store = make_store()
    _fill(store, make_item, 2, 2)
    with pytest.raises(error) as raised:
        retrieve(store, RetrieveRequest(queries=queries, encoder_id=encoder_id))
    assert raised.value.detail.startswith(detail)


def test_stored_and_inline_anchors_are_batched_together_stored_first(make_store, make_item):
    store = make_store(success_capacity=50, failure_capacity=50)
    successes, _ = _fill(store, make_item)
    request = BatchRequest(
        encoder_id=ENCODER, anchor_ids=successes[:2], anchors=[_inline_anchor(basis(0))], k=5, seed=0
    )
    batches = build_batches(store, request).batches
    assert [b.anchor.id if b.anchor else None for b in batches] == [*successes[:2], None]
    assert all(len(b.successes) == 3 and len(b.failures) == 2 for b in batches)


def test_inline_anchor_labels_drive_same_task_and_same_episode(make_store, make_item):
    """An inline anchor's task and episode id filter its draws as a stored anchor's do."""
    store = make_store(success_capacity=50, failure_capacity=50)
    store.insert([make_item(basis(0), task="stack", episode_id="mine") for _ in range(4)])
    store.insert([make_item(basis(0), task="push", episode_id="other") for _ in range(4)])
    store.insert([make_item(basis(0), task="stack", episode_id="other") for _ in range(2)])
    anchor = _inline_anchor(basis(0), task="stack", episode_id="mine")
    for seed in range(5):
        same_task = BatchRequest(
            encoder_id=ENCODER, anchors=[anchor], k=10, n_success=6, n_failure=0, same_task=True, seed=seed
        )
        (batch,) = build_batches(store, same_task).batches
        assert len(batch.successes) == 6 and {s.record.task for s in batch.successes} == {"stack"}
        other_episode = same_task.model_copy(update={"same_task": False, "exclude_same_episode": True})
        (batch,) = build_batches(store, other_episode).batches
        assert len(batch.successes) == 6 and {s.record.episode_id for s in batch.successes} == {"other"}


def test_batch_draws_report_their_similarity_to_the_anchor(make_store, make_item):
    """Retrieval draws carry sim(anchor, experience): exact for an inline anchor, and a stored anchor is
    searched as the float32 vector the index holds (the similarity is a float32 inner product)."""
    store = make_store(success_capacity=50, failure_capacity=50)
    near = [1.0, 0.5] + [0.0] * (DIM - 2)
    store.insert([make_item(near), make_item(near, success=False)])
    request = BatchRequest(
        encoder_id=ENCODER, anchors=[_inline_anchor(basis(0))], k=1, n_success=1, n_failure=1, seed=0
    )
    (batch,) = build_batches(store, request).batches
    for sample in batch.successes + batch.failures:
        assert sample.similarity == pytest.approx(1.0 / np.sqrt(1.25), abs=1e-6)
    successes, _ = _fill(store, make_item)
    stored = BatchRequest(encoder_id=ENCODER, anchor_ids=successes[:3], k=5, seed=0)
    drawn = [d for b in build_batches(store, stored).batches for d in b.successes + b.failures]
    similarities = [d.similarity for d in drawn if d.similarity is not None]
    assert len(similarities) == 15 and all(-1.0 <= s <= 1.0 for s in similarities)
    assert all(float(np.float32(s)) == s for s in similarities)


def test_replay_draws_before_the_given_replay_cycle_or_else_the_current_cycle(make_store, make_item):
    store = make_store(success_capacity=100, failure_capacity=50)
    cycle0 = store.insert([make_item(episode_id="c0") for _ in range(4)]).ids
    store.advance_cycle()
    cycle1 = store.insert([make_item(episode_id="c1") for _ in range(4)]).ids
    store.advance_cycle()
    cycle2 = store.insert([make_item(episode_id="c2") for _ in range(4)]).ids
    base = BatchRequest(
        encoder_id=ENCODER, anchor_ids=cycle2[:1], n_success=0, n_failure=0, n_replay=12, seed=0
    )

    def replayed(**update):
        (batch,) = build_batches(store, base.model_copy(update=update)).batches
        assert len(batch.replayed) == 12
        return {r.record.id for r in batch.replayed}, {r.probability for r in batch.replayed}

    ids, probabilities = replayed()  # default: before the store's cycle 2
    assert ids == set(cycle0 + cycle1) and probabilities == {1 / 8}
    ids, probabilities = replayed(replay_cycle=1)
    assert ids == set(cycle0) and probabilities == {1 / 4}
    ids, _ = replayed(replay_cycle=2)
    assert ids == set(cycle0 + cycle1)


def test_uniform_sampling_of_an_empty_buffer_draws_nothing(make_store, make_item):
    store = make_store()
    ids = store.insert([make_item(success=True)]).ids
    for seed in range(5):
        request = BatchRequest(
            encoder_id=ENCODER, anchor_ids=ids, retrieval=False, n_success=2, n_failure=2, seed=seed
        )
        (batch,) = build_batches(store, request).batches
        assert batch.successes == [] and batch.failures == [] and batch.replayed == []
    # replay with nothing from earlier cycles: no replayed draws either
    (batch,) = build_batches(store, request.model_copy(update={"n_replay": 3})).batches
    assert batch.replayed == []


def test_an_unseeded_request_draws_a_31_bit_seed_that_reproduces_it(make_store, make_item):
    store = make_store(success_capacity=50, failure_capacity=50)
    successes, _ = _fill(store, make_item)
    request = BatchRequest(encoder_id=ENCODER, anchor_ids=successes[:2], k=8)
    seeds = []
    for _ in range(32):
        response = build_batches(store, request)
        assert isinstance(response.seed, int) and 0 <= response.seed < 2**31
        seeds.append(response.seed)
    assert max(seeds) >= 2**16  # drawn from the whole 31-bit range
    again = build_batches(store, request.model_copy(update={"seed": response.seed}))
    assert again.seed == response.seed
    assert [[s.record.id for s in b.successes + b.failures] for b in again.batches] == [
        [s.record.id for s in b.successes + b.failures] for b in response.batches
    ]


def test_probabilities_of_no_hits_are_empty():
    p = sampling_probabilities(np.empty(0), np.empty(0))
    assert p.shape == (0,)


def test_draw_returns_integer_indices_even_when_empty():
    rng = np.random.default_rng(0)
    candidates = np.asarray([10, 20, 30])
    for probabilities, n in ((np.asarray([0.5, 0.5, 0.0]), 0), (np.zeros(3), 2), (np.empty(0), 1)):
        drawn = draw(rng, probabilities, n)
        assert drawn.shape == (0,) and drawn.dtype == np.int64
        assert candidates[drawn].tolist() == []  # usable as an index


def test_draw_of_exactly_as_many_as_the_positive_candidates_draws_in_probability_order():
    """n equal to the positive candidates: all of them, the first drawn by p (not a uniform shuffle)."""
    p = np.asarray([0.96, 0.02, 0.02, 0.0])
    firsts = []
    for seed in range(200):
        drawn = draw(np.random.default_rng(seed), p, 3)
        assert sorted(drawn.tolist()) == [0, 1, 2]
        firsts.append(int(drawn[0]))
    assert firsts.count(0) > 170  # ~96% by p; a uniform shuffle would give ~33%


def test_draw_refills_only_by_the_probabilities():
    """Beyond the positive candidates, the extra draws follow p too: a zero-probability one never comes."""
    p = np.asarray([0.7, 0.3, 0.0, 0.0])
    extras = []
    for seed in range(100):
        drawn = draw(np.random.default_rng(seed), p, 6)
        assert len(drawn) == 6 and set(drawn[:2].tolist()) == {0, 1}
        extras += drawn[2:].tolist()
    assert set(extras) == {0, 1}
    assert 0.6 < extras.count(0) / len(extras) < 0.8


def test_domain_and_source_filters_restrict_retrieval_and_batches(make_store, make_item):
    store = make_store(success_capacity=50, failure_capacity=50)
    for domain in ("sim", "real"):
        for source in ("demonstration", "policy"):
            store.insert(
                [make_item(basis(0), domain=domain, source=source, success=s) for s in (True, True, False)]
            )
    cases = [({"domain": "real"}, {("real", "demonstration"), ("real", "policy")})]
    cases += [({"source": "demonstration"}, {("sim", "demonstration"), ("real", "demonstration")})]
    cases += [({"domain": "sim", "source": "policy"}, {("sim", "policy")})]
    for filters, allowed in cases:
        request = RetrieveRequest(
            queries=[basis(0)], encoder_id=ENCODER, k=50, filters=RetrievalFilters(**filters)
        )
        (result,) = retrieve(store, request).results
        assert result.success.size == 2 * len(allowed) and result.failure.size == len(allowed)
        assert {h.domain for h in result.success.hits} == {d for d, _ in allowed}
        batch_request = BatchRequest(
            encoder_id=ENCODER,
            anchors=[_inline_anchor(basis(0))],
            k=50,
            n_success=8,
            n_failure=4,
            filters=RetrievalFilters(**filters),
            seed=0,
        )
        (batch,) = build_batches(store, batch_request).batches
        drawn = batch.successes + batch.failures
        assert len(drawn) == 12 and {(d.record.domain, d.record.source) for d in drawn} == allowed


def test_the_instruction_filter_keeps_one_command_and_survives_a_reopen(make_store, make_item):
    store = make_store(success_capacity=50, failure_capacity=50)
    for instruction in ("stack the bowls", "push the bowl", "stack the bowls"):
        store.insert([make_item(basis(0), instruction=instruction, success=True)])
    request = RetrieveRequest(
        queries=[basis(0)],
        encoder_id=ENCODER,
        k=10,
        buffers=["success"],
        filters=RetrievalFilters(instruction="stack the bowls"),
        include_records=True,
    )
    (result,) = retrieve(store, request).results
    assert result.success.size == 2
    assert {hit.record.instruction for hit in result.success.hits} == {"stack the bowls"}
    assert all(hit.record.embedding is not None for hit in result.success.hits)
    bare = request.model_copy(update={"include_embeddings": False})
    (labels_only,) = retrieve(store, bare).results
    assert [h.record.embedding for h in labels_only.success.hits] == [None, None]
    assert [h.record.action_chunk for h in labels_only.success.hits] == [
        h.record.action_chunk for h in result.success.hits
    ]
    store.close()
    (again,) = retrieve(make_store(success_capacity=50, failure_capacity=50), request).results
    assert again.success.size == 2  # the index rebuilt from the database knows each row's command
    unknown = request.model_copy(update={"filters": RetrievalFilters(instruction="open the door")})
    (none,) = retrieve(make_store(success_capacity=50, failure_capacity=50), unknown).results
    assert none.success.size == 0 and none.success.hits == []


def test_a_retrieval_runs_inline_only_when_cheap_and_nothing_would_make_it_wait(make_store, make_item):
    from expres.services.memory.retrieval import INLINE_SCAN_ROWS, runs_inline

    store = make_store(success_capacity=50, failure_capacity=50)
    _fill(store, make_item)
    one = RetrieveRequest(queries=[basis(0)], encoder_id=ENCODER)
    assert store.scan_rows(["success", "failure"]) == 40 and runs_inline(store, one)
    assert not runs_inline(store, one.model_copy(update={"include_records": True}))  # a database read
    many = RetrieveRequest(queries=[basis(0)] * (INLINE_SCAN_ROWS // 40 + 1), encoder_id=ENCODER)
    assert not runs_inline(store, many)  # the scan would hold the event loop
    holding, release = threading.Event(), threading.Event()

    def write() -> None:
        with store._index_lock.writing():
            holding.set()
            release.wait(10)

    writer = threading.Thread(target=write)
    writer.start()
    try:
        assert holding.wait(10) and store.writing and not runs_inline(store, one)
    finally:
        release.set()
        writer.join()
    assert not store.writing and runs_inline(store, one)
