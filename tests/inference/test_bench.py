"""`expres bench inference` end to end on a tiny checkpoint: the services start as processes, every
figure is computed from real requests, and none of them failed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from clients.cli import main
from tests.inference.support import EMBED_DIM, make_tiny_checkpoint

pytestmark = [pytest.mark.integration, pytest.mark.slow]


@pytest.mark.parametrize("encoding", [None, "png"])  # None: the default, raw pixels
def test_bench_inference_times_every_arm_and_reports_the_targets(
    encoding: str | None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    checkpoint = make_tiny_checkpoint(tmp_path / "checkpoint")
    monkeypatch.setenv("EXPRES_EMBEDDING_DIM", str(EMBED_DIM))
    argv = ["bench", "inference", "--checkpoint", str(checkpoint), "--json", "--requests", "12"]
    argv += [] if encoding is None else ["--encoding", encoding]
    assert main([*argv, "--clients", "3", "--seconds", "1", "--image-size", "48", "--workers", "2"]) == 0
    figures = json.loads(capsys.readouterr().out)

    assert figures["image"] == f"48x48 {encoding or 'raw'}" and figures["batch_workers"] == 2
    for arm in ("in_process", "http_1_client", "http_1_client_httpx"):
        assert 0 < figures[arm]["p50_ms"] <= figures[arm]["p99_ms"], arm
    many = figures["http_3_clients"]
    assert many["errors"] == 0 and many["requests_per_s"] > 0 and 1 <= many["mean_batch_size"] <= 3
    ratio = figures["http_1_client"]["p50_ms"] / figures["in_process"]["p50_ms"]
    assert figures["http_over_in_process_p50"] == pytest.approx(ratio)
    gain = many["requests_per_s"] / figures["http_1_client_httpx"]["requests_per_s"]
    assert figures["throughput_gain"] == pytest.approx(gain)
    assert set(figures["targets"]) == {"http_over_in_process_p50", "throughput_gain"}
