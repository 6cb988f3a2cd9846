"""Sampling probabilities, the sampling distribution, batch construction and its ablation switches."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.memory import BatchRequest, RetrievalFilters, RetrieveRequest
from services.common.exceptions import ConflictError, InvalidInputError, NotFoundError
from services.memory.retrieval import build_batches, draw, retrieve, sampling_probabilities
from tests.memory.conftest import DIM, ENCODER, basis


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
