"""The vector indexes on their own: compact removal, filters, and the IVF index after training."""

from __future__ import annotations

import numpy as np

from expres.services.memory.index import ExactIndex, IvfIndex, RowFilter, RowMeta


def unit(rng, n, dim=8):
    vectors = rng.normal(size=(n, dim)).astype(np.float32)
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


def metas(n, task="t"):
    return [RowMeta(task, "d", "policy", f"e{i}", 0) for i in range(n)]


def test_exact_index_stays_correct_through_removals():
    rng = np.random.default_rng(0)
    vectors = unit(rng, 100)
    index = ExactIndex(8)
    index.add(list(range(100)), vectors, metas(100))
    index.remove(range(0, 100, 3))
    kept = np.asarray([i for i in range(100) if i % 3])
    query = unit(rng, 1)
    expected = kept[np.argsort(-(vectors[kept] @ query[0]))[:5]]
    assert index.search(query, 5, RowFilter())[1][0].tolist() == expected.tolist()
    assert np.allclose(index.vectors_of([1, 98]), vectors[[1, 98]])
    assert len(index) == len(kept)


def test_ivf_index_trains_and_finds_near_duplicates():
    rng = np.random.default_rng(1)
    vectors = unit(rng, 400)
    index = IvfIndex(8, nlist=4, nprobe=4)  # trains at 160 vectors; nprobe = nlist: exhaustive
    index.add(list(range(100)), vectors[:100], metas(100))
    assert not index.trained
    index.add(list(range(100, 400)), vectors[100:], metas(300, task="u"))
    assert index.trained and len(index) == 400
    similarities, ids = index.search(vectors[[7, 250]], 1, RowFilter())
    assert ids[:, 0].tolist() == [7, 250] and np.allclose(similarities[:, 0], 1.0, atol=1e-5)
    index.remove([7])
    assert 7 not in index.search(vectors[[7]], 3, RowFilter())[1][0].tolist()
    only_u = index.search(vectors[[3]], 5, RowFilter(task="u"))[1][0]
    assert all(i >= 100 for i in only_u.tolist())


def clustered(rng, n, dim, noise=0.05):
    centres = unit(rng, max(n // 50, 1), dim)
    vectors = centres[rng.integers(0, len(centres), n)] + noise * rng.normal(size=(n, dim))
    return (vectors / np.linalg.norm(vectors, axis=1, keepdims=True)).astype(np.float32)


def test_sq8_index_finds_what_exact_search_finds_with_exact_similarities():
    from expres.services.memory.index import Sq8Index

    rng = np.random.default_rng(2)
    dim, n = 64, 3000
    vectors = clustered(rng, n, dim)
    exact, quantised = ExactIndex(dim), Sq8Index(dim, rerank=32, train_min=500)
    for index in (exact, quantised):
        index.add(list(range(400)), vectors[:400], metas(400))
    assert not quantised.quantised  # too few rows to fit the quantiser: exact
    for index in (exact, quantised):
        index.add(list(range(400, n)), vectors[400:], metas(n - 400, task="u"))
    assert quantised.quantised and len(quantised) == n
    queries = clustered(rng, 50, dim)
    want_s, want = exact.search(queries, 5, RowFilter())
    got_s, got = quantised.search(queries, 5, RowFilter())
    recall = np.mean([len(set(a) & set(b)) / 5 for a, b in zip(got.tolist(), want.tolist(), strict=True)])
    assert recall >= 0.99
    same = got == want
    assert np.allclose(got_s[same], want_s[same], atol=1e-6)  # re-ranked in float32: exact values
    # A filter that keeps most rows goes through the quantised scan; one that keeps few, exact.
    assert set(quantised.search(queries, 5, RowFilter(task="u"))[1].ravel()) <= set(range(400, n))
    few = quantised.search(queries[:1], 5, RowFilter(task="t"))
    assert few[1][0].tolist() == exact.search(queries[:1], 5, RowFilter(task="t"))[1][0].tolist()


def test_sq8_index_forgets_removed_rows_and_refits_as_it_grows():
    from expres.services.memory.index import Sq8Index

    rng = np.random.default_rng(3)
    dim = 32
    vectors = clustered(rng, 2000, dim)
    index = Sq8Index(dim, rerank=16, train_min=300)
    index.add(list(range(300)), vectors[:300], metas(300))
    first = index._fitted_at
    index.add(list(range(300, 2000)), vectors[300:], metas(1700))
    assert first == 300 and index._fitted_at == 2000  # refitted once it had doubled
    index.remove(range(0, 2000, 2))
    found = index.search(vectors[:20], 3, RowFilter())[1]
    assert (found % 2 == 1).all() and len(index) == 1000
    assert found[1][0] == 1  # a row still present finds itself
