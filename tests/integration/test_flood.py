"""`expres bench flood` on a tiny checkpoint: with the per-key limits on, the flooding robot is answered
429 and every normal robot's outcome is acknowledged; with them off, nothing is refused."""

from __future__ import annotations

from pathlib import Path

import pytest

from expres.services.benchmarks.flood import FloodSettings, format_flood, run_flood
from tests.support.policy import EMBED_DIM, make_tiny_checkpoint

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_the_flooder_is_limited_and_the_normal_robots_are_not(tmp_path: Path) -> None:
    settings = FloodSettings(
        checkpoint=make_tiny_checkpoint(tmp_path / "checkpoint"),
        service_env={"EXPRES_EMBEDDING_DIM": str(EMBED_DIM)},
        normal_robots=3,
        flood_threads=2,
        phase_s=3.0,
        rate_limits={"robot.act": "40/s burst 40", "robot.write": "8/s burst 8"},
        repeats=2,
    )
    report = run_flood(settings, root=tmp_path / "run")
    limited, unlimited = report["with_limits"]["flood"], report["without_limits"]["flood"]
    assert limited["flood_refused_429"] > 0 and limited["flood_sent"] > limited["flood_acknowledged"]
    for phase in (report["with_limits"]["quiet"], limited):
        assert phase["normal_acts"] > 0 and phase["act_failures"] == 0
        assert phase["outcomes_acknowledged"] == phase["outcomes_reported"] > 0
        assert phase["normal_rate_limited"] == 0
    assert unlimited["flood_refused_429"] == 0 and unlimited["flood_acknowledged"] > 0
    assert len(report["with_limits"]["repeats"]["flood"]) == 2
    assert "act p99 during the flood" in format_flood(report)
