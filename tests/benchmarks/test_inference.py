"""`expres bench inference`: end to end on a tiny checkpoint (the services start as processes, every
figure is computed from real requests, and none of them failed), and the summary of repeated runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from expres.clients.cli import main
from tests.support.policy import EMBED_DIM, make_tiny_checkpoint


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.parametrize("encoding", [None, "png"])  # None: the default, raw pixels
def test_bench_inference_times_every_arm_and_reports_the_targets(
    encoding: str | None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    checkpoint = make_tiny_checkpoint(tmp_path / "checkpoint")
    monkeypatch.setenv("EXPRES_EMBEDDING_DIM", str(EMBED_DIM))
    argv = ["bench", "inference", "--checkpoint", str(checkpoint), "--json", "--requests", "12"]
    argv += ["--sites", "2"] if encoding is None else ["--encoding", encoding, "--sites", "0"]
    assert main([*argv, "--clients", "3", "--seconds", "1", "--image-size", "48", "--workers", "2"]) == 0
    figures = json.loads(capsys.readouterr().out)

    assert figures["image"] == f"48x48 {encoding or 'raw'}" and figures["batch_workers"] == 2
    (run,) = figures["runs"]
    for arm in ("in_process", "http_1_client", "http_1_client_httpx", "stream_1_client"):
        assert 0 < run[arm]["p50_ms"] <= run[arm]["p99_ms"], arm
    many, streams = run["http_3_clients"], run["stream_3_clients"]
    for window in (many, streams):
        assert window["errors"] == 0 and window["requests_per_s"] > 0 and 1 <= window["mean_batch_size"] <= 3
    # the stream's queries ran the model: their replies carry the forward pass's time
    assert (
        run["stream_1_client"]["forward_p50_ms"] > 0 and run["stream_1_client"]["outside_service_p50_ms"] > 0
    )
    assert run["stream_over_in_process_p50"] == pytest.approx(
        run["stream_1_client"]["p50_ms"] / run["in_process"]["p50_ms"]
    )
    assert run["stream_throughput_gain"] == pytest.approx(
        streams["requests_per_s"] / run["stream_1_client"]["requests_per_s"]
    )
    parts = run["http_1_client"]
    assert (
        parts["forward_p50_ms"] > 0 and parts["in_service_p50_ms"] > 0 and parts["outside_service_p50_ms"] > 0
    )
    # a request that asks for nothing costs less than one that runs the model; the server stack alone
    # (a no-op app under the same uvicorn) was timed beside them
    assert 0 < parts["floor_p50_ms"] < parts["p50_ms"] and parts["noop_floor_p50_ms"] > 0
    # The parts are medians of per-request differences: together about the round trip, never far above.
    assert (
        sum(parts[f"{p}_p50_ms"] for p in ("forward", "in_service", "outside_service")) < 2 * parts["p50_ms"]
    )
    ratio = run["http_1_client"]["p50_ms"] / run["in_process"]["p50_ms"]
    assert run["http_over_in_process_p50"] == pytest.approx(ratio)
    gain = many["requests_per_s"] / run["http_1_client_httpx"]["requests_per_s"]
    assert run["throughput_gain"] == pytest.approx(gain)
    summary = figures["summary"]
    assert summary["http_over_in_process_p50"]["median"] == pytest.approx(ratio)
    assert summary["throughput_gain"]["runs_meeting_target"] == float(gain >= 2.0)
    targets = {
        "http_over_in_process_p50": "<= 1.2",
        "stream_over_in_process_p50": "<= 1.2",
        "throughput_gain": ">= 2.0",
        "stream_throughput_gain": ">= 2.0",
    }
    if encoding is not None:  # --sites 0: no mixed-adapter or routing arm
        assert figures["targets"] == targets and "mixed_over_one_adapter" not in run
        return
    assert figures["targets"] == {
        **targets,
        "mixed_over_one_adapter": ">= 0.8",
        "routing_added_p50_ms": "<= 1.0",
    }
    one, mixed = run["http_3_clients_one_adapter"], run["http_3_clients_2_sites"]
    assert one["errors"] == mixed["errors"] == 0 and mixed["requests_per_s"] > 0
    assert run["mixed_over_one_adapter"] == pytest.approx(mixed["requests_per_s"] / one["requests_per_s"])
    routed, explicit = run["first_query_routed"], run["first_query_explicit"]
    assert run["routing_added_p50_ms"] == pytest.approx(routed["p50_ms"] - explicit["p50_ms"])
    steered, unsteered = run["query_steered"], run["query_unsteered"]
    assert unsteered["p50_ms"] > 0 and steered["p50_ms"] > 0
    assert run["steering_added_p50_ms"] == pytest.approx(steered["p50_ms"] - unsteered["p50_ms"])


def test_repeated_runs_are_summarised_by_median_range_and_runs_meeting_each_target() -> None:
    from expres.services.benchmarks.inference import summarise

    runs = [
        {"http_over_in_process_p50": r, "throughput_gain": g}
        for r, g in ((1.2, 2.5), (1.4, 1.9), (1.15, 2.1))
    ]
    summary = summarise(runs)
    assert summary["http_over_in_process_p50"] == {
        "median": 1.2,
        "min": 1.15,
        "max": 1.4,
        "runs_meeting_target": 2.0,
    }
    assert summary["throughput_gain"] == {"median": 2.1, "min": 1.9, "max": 2.5, "runs_meeting_target": 2.0}


def test_bench_inference_refuses_zero_runs() -> None:
    with pytest.raises(SystemExit, match="--runs"):
        main(["bench", "inference", "--runs", "0"])
