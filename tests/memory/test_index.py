"""The vector indexes on their own: compact removal, filters, the IVF index after training, and the
quantised scans (8-bit and 1-bit codes) with their exact re-rank."""

from __future__ import annotations

import numpy as np
import pytest

from expres.services.memory.index import BinaryIndex, ExactIndex, IvfIndex, RowFilter, RowMeta, Sq8Index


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


def near(rng, vectors, m, noise=0.01):
    """Queries a little off stored rows: a robot's frame near frames it has seen."""
    picked = vectors[rng.integers(0, len(vectors), m)] + noise * rng.normal(size=(m, vectors.shape[1]))
    return (picked / np.linalg.norm(picked, axis=1, keepdims=True)).astype(np.float32)


SHORT_LIST_INDEXES = {"sq8": Sq8Index, "binary": BinaryIndex}


@pytest.mark.parametrize("kind", SHORT_LIST_INDEXES)
def test_a_short_list_index_finds_what_exact_search_finds_with_exact_similarities(kind):
    rng = np.random.default_rng(2)
    # One bit per dimension says little in 64 dimensions; the encoder's embeddings have 1024.
    dim, n = (64 if kind == "sq8" else 512), 3000
    vectors = clustered(rng, n, dim, noise=0.02)  # members of a cluster at cosine ~0.8, as frames are
    # A short list of at least a cluster's size (50 here), as the binary codes need.
    exact, quantised = ExactIndex(dim), SHORT_LIST_INDEXES[kind](dim, rerank=64, train_min=500)
    for index in (exact, quantised):
        index.add(list(range(400)), vectors[:400], metas(400))
    assert not quantised.quantised  # too few rows to fit the codes: exact
    for index in (exact, quantised):
        index.add(list(range(400, n)), vectors[400:], metas(n - 400, task="u"))
    assert quantised.quantised and len(quantised) == n
    queries = near(rng, vectors, 50)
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


@pytest.mark.parametrize("kind", SHORT_LIST_INDEXES)
def test_a_short_list_index_forgets_removed_rows_and_refits_as_it_grows(kind):
    rng = np.random.default_rng(3)
    dim = 32
    vectors = clustered(rng, 2000, dim)
    index = SHORT_LIST_INDEXES[kind](dim, rerank=16, train_min=300)
    index.add(list(range(300)), vectors[:300], metas(300))
    first = index._fitted_at
    index.add(list(range(300, 2000)), vectors[300:], metas(1700))
    assert first == 300 and index._fitted_at == 2000  # refitted once it had doubled
    index.remove(range(0, 2000, 2))
    found = index.search(vectors[:20], 3, RowFilter())[1]
    assert (found % 2 == 1).all() and len(index) == 1000
    assert found[1][0] == 1  # a row still present finds itself


def test_binary_codes_follow_rows_added_after_the_fit_and_moved_by_removals():
    rng = np.random.default_rng(4)
    dim = 100  # not a multiple of 8: the last byte is padded
    vectors = clustered(rng, 1500, dim)
    index = BinaryIndex(dim, rerank=8, train_min=400)
    index.add(list(range(400)), vectors[:400], metas(400))  # fitted here
    for start in range(400, 700, 100):  # added one batch at a time, coded on arrival, no refit
        index.add(list(range(start, start + 100)), vectors[start : start + 100], metas(100))
    assert index._fitted_at == 400
    index.remove(range(0, 700, 3))
    kept = [i for i in range(700) if i % 3]
    for i in kept:  # every row's code is its own, wherever compaction moved it
        row = index.rows.row_of[i]
        assert (index._codes[row] == index._encode(vectors[[i]])[0]).all()
    found = index.search(vectors[kept[:30]], 1, RowFilter())[1][:, 0]
    assert found.tolist() == kept[:30]
    # Removing only the last rows moves nothing, and the scan must forget them all the same.
    last = max(kept)
    index.remove([last])
    assert last not in index.search(vectors[[last]], 5, RowFilter())[1][0].tolist()
    # Rows added after a removal are scanned too (the scan's copy is rebuilt, then appended to).
    index.add(list(range(700, 800)), vectors[700:800], metas(100))
    assert index.search(vectors[750:760], 1, RowFilter())[1][:, 0].tolist() == list(range(750, 760))


def test_binary_codes_of_uncentred_embeddings_still_tell_neighbours_apart():
    # Embeddings of one encoder share a large common direction: without the centre every sign is the
    # same and the Hamming distance says nothing.
    rng = np.random.default_rng(5)
    dim, n = 512, 4000
    common = np.full(dim, 3 / np.sqrt(dim), dtype=np.float32)  # 3x a unit vector, every component alike

    def shifted(x):
        x = x + common
        return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)

    base = clustered(rng, n, dim, noise=0.02)
    vectors, queries = shifted(base), shifted(near(rng, base, 40))
    exact, binary = ExactIndex(dim), BinaryIndex(dim, rerank=100, train_min=1000)
    for index in (exact, binary):
        index.add(list(range(n)), vectors, metas(n))
    want = exact.search(queries, 5, RowFilter())[1]
    got = binary.search(queries, 5, RowFilter())[1]
    assert (
        np.mean([len(set(a) & set(b)) / 5 for a, b in zip(got.tolist(), want.tolist(), strict=True)]) >= 0.99
    )
    assert len(np.unique(binary._codes[:n], axis=0)) > n // 2  # the codes differ between rows
