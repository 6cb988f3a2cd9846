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
