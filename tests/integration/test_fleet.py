"""`expres bench fleet` as a test: the same function, a tiny checkpoint, a short load, a small scale run.
The fleet (PostgreSQL + 2 + 2 + 2) and the single SQLite node must both lose nothing acknowledged, run
every job once with one adapter, and the replicas must see each other's writes."""

from __future__ import annotations

import pytest

from expres.services.benchmarks.fleet import FleetSettings, format_fleet, run_fleet
from tests.support.policy import EMBED_DIM, make_tiny_checkpoint

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_the_fleet_benchmark_keeps_its_invariants(tmp_path, postgres_cluster):
    # postgres_cluster: skips (or fails under EXPRES_TEST_POSTGRES=require) where PostgreSQL cannot run.
    settings = FleetSettings(
        robots=4,
        seconds=4.0,
        jobs=2,
        job_overrides={"steps": 3, "grad_accumulation": 1},
        checkpoint=make_tiny_checkpoint(tmp_path / "checkpoint"),
        service_env={"EXPRES_EMBEDDING_DIM": str(EMBED_DIM)},
    )
    report = run_fleet(settings, scale=[1500], dim=EMBED_DIM, root=tmp_path / "run")
    for side in (report["fleet"], report["single"]):
        assert side["failed_requests"] == 0, side["failures"]
        assert side["acknowledged_outcomes"] > 0
        assert (side["missing"], side["duplicated"]) == (0, 0)
        assert side["jobs_succeeded"] == side["jobs"] == 2, side["job_errors"]
        assert side["jobs_claimed_more_than_once"] == 0
        assert side["jobs_without_exactly_one_adapter"] == 0
    fleet = report["fleet"]
    assert fleet["replication_probes"] > 0 and fleet["replication_missed"] == 0
    assert report["single"]["replication_probes"] == 0
    (scale,) = report["scale"]
    assert scale["experiences"] == 1500 and scale["retrieve_p50_ms_exact"] > 0 and scale["rss_mb_exact"] > 0
    table = format_fleet(report)
    assert "on PostgreSQL" in table and "on SQLite" in table and "1,500" in table
