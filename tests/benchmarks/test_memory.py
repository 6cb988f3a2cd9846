"""`expres bench memory` pieces on tiny data: the figures are computed, the argument parsing refuses nonsense."""

from __future__ import annotations

import numpy as np
import pytest

from expres.services.benchmarks.memory import bench_float16, bench_ivf, parse_sizes
from tests.support.memory import select_backend


@pytest.fixture(autouse=True, params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str | None:
    """Each test runs on both memory backends, as the memory suite's do (the stores the benchmarks open
    read EXPRES_DATABASE_URL)."""
    return select_backend(request, monkeypatch)


def test_sizes_parse_and_refuse_nonsense():
    assert parse_sizes("50, 10000,", "--sizes") == [50, 10000]
    assert parse_sizes("", "--approx-sizes") == []
    for text in ("0", "-5", "1e6", "ten"):
        with pytest.raises(SystemExit, match="--approx-sizes"):
            parse_sizes(text, "--approx-sizes")


def test_float16_recall_is_measured_against_float32():
    figures = bench_float16(64, 2000, 20, np.random.default_rng(0))
    assert figures["N"] == 2000 and figures["bytes_per_embedding"] == 128
    assert 0.9 <= figures["recall_at_5"] <= 1.0


def test_ivf_recall_grows_with_nprobe_and_reaches_exact():
    figures = bench_ivf(32, 3000, 20, np.random.default_rng(0), nlist=16)
    recalls = [entry["recall_at_5"] for entry in figures["by_nprobe"]]
    assert figures["nlist"] == 16 and recalls == sorted(recalls)
    assert recalls[-1] == pytest.approx(1.0)  # nprobe 32 >= nlist 16: every cell is scanned


def test_retrieve_is_timed_in_process_and_over_http_through_both_clients():
    from expres.services.benchmarks.memory import bench_retrieve

    figures = bench_retrieve(16, 50, 3, np.random.default_rng(0))
    for name in ("in_process_search", "numpy_brute_force", "http_retrieve", "http_retrieve_httpx"):
        assert 0 < figures[name]["p50_ms"] <= figures[name]["p99_ms"]
    assert figures["N_per_buffer"] == 50 and figures["http_over_in_process_search"] > 0


def test_keep_alive_client_refuses_a_url_without_a_port():
    from expres.services.benchmarks.http import KeepAliveClient

    with pytest.raises(ValueError, match="http://127.0.0.1:8000"):
        KeepAliveClient("http://localhost")


@pytest.mark.sqlite_only  # stores side by side, each in its own SQLite file
def test_the_quantised_indexes_are_timed_beside_exact_in_process_and_over_http_with_their_recall():
    from expres.services.benchmarks.memory import bench_quantised

    figures = bench_quantised(32, 1500, 5, np.random.default_rng(0))
    assert figures["N_per_buffer"] == 1500 and set(figures["kinds"]) == {"exact", "sq8", "binary"}
    assert figures["kinds"]["exact"]["recall_at_5"] == 1.0 and figures["kinds"]["sq8"]["recall_at_5"] >= 0.95
    assert 0.0 < figures["kinds"]["binary"]["recall_at_5"] <= 1.0  # 32 bits say little: measured, not bounded
    for kind in figures["kinds"].values():
        for arm in ("in_process", "http"):
            assert 0 < kind[arm]["p50_ms"] <= kind[arm]["p99_ms"]
    noop, healthz = figures["http_floor"]["noop_app"], figures["http_floor"]["service_healthz"]
    assert 0 < noop["p50_ms"] <= noop["p99_ms"] and 0 < healthz["p50_ms"] <= healthz["p99_ms"]


@pytest.mark.sqlite_only  # no store at all: one backend is enough
def test_the_noop_server_answers_any_request_at_once_and_stops(tmp_path):
    from expres.clients.supervisor import http_status
    from expres.services.benchmarks.http import KeepAliveClient, NoopServer

    with NoopServer(log_path=tmp_path / "noop.log") as server, KeepAliveClient(server.url) as client:
        assert client.get("/any/path") == b"{}" and client.post("/v1/retrieve", b'{"queries": []}') == b"{}"
        url = server.url
    assert http_status(url + "/", timeout=0.5) is None  # stopped with the block


@pytest.mark.sqlite_only  # no store at all: one backend is enough
def test_a_noop_server_that_cannot_start_says_why(tmp_path):
    import socket

    from expres.services.benchmarks.http import NoopServer

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        server = NoopServer(port=taken.getsockname()[1], log_path=tmp_path / "noop.log")
        with pytest.raises(RuntimeError, match="address already in use"):
            server.__enter__()


def test_alternate_timing_switches_stores_by_blocks_and_times_each_warm(monkeypatch):
    from expres.services.benchmarks import memory as bench

    calls: list[str] = []
    timed: list[int] = []
    real_percentiles = bench._percentiles

    def counting(samples):
        timed.append(len(samples))
        return real_percentiles(samples)

    monkeypatch.setattr(bench, "_percentiles", counting)
    bench._time_in_rotation([lambda: calls.append("a"), lambda: calls.append("b")], repeats=6, block=3)
    # warm-up a b, then per round one untimed refill and 3 timed calls of each; 2 rounds
    assert "".join(calls) == "ab" + ("a" * 4 + "b" * 4) * 2
    assert timed == [6, 6]
    calls.clear()
    bench._time_in_rotation([lambda: calls.append("a"), lambda: calls.append("b")], repeats=2)
    assert "".join(calls) == "ab" + "abab"  # block 1: strict rotation, every call timed
