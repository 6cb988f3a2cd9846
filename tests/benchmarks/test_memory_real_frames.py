"""`expres bench memory --real-episodes`: the quantised indexes' recall on frames the simulator rendered and
the shipped encoder embedded (no database involved, so not run per backend)."""

from __future__ import annotations

import numpy as np

from expres.services.benchmarks.memory import BINARY_RERANK_SIZES, QUANTISED_KINDS, bench_real_recall


def test_real_frame_recall_is_measured_on_held_out_episodes():
    figures = bench_real_recall(1, 20, np.random.default_rng(0))  # 10 episodes: one held out
    assert 0 < figures["queries"] <= 20 and figures["frames_indexed"] > 100
    assert 0.5 < figures["exact_top5_mean_similarity"] <= 1.0
    # Below the codes' training size every index searches exactly: equal to exact, by construction.
    assert figures["recall_at_5"] == {kind: 1.0 for kind in QUANTISED_KINDS}
    assert figures["binary_recall_at_5_by_rerank"] == {size: 1.0 for size in BINARY_RERANK_SIZES}
