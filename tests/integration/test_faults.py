"""The fault scenarios of `expres bench faults` as tests: the same functions, a tiny checkpoint, a
smaller load. Each asserts every invariant its scenario checks (listed in the failure message with the
figures), so a regression in crash safety, graceful shutdown or hot-swap shows up here."""

from __future__ import annotations

from pathlib import Path

import pytest

from expres.services.benchmarks.faults import SCENARIOS, FaultResult, FaultSettings
from tests.support.policy import EMBED_DIM, make_tiny_checkpoint

pytestmark = [pytest.mark.integration, pytest.mark.slow]


@pytest.fixture(scope="module")
def settings(tmp_path_factory: pytest.TempPathFactory) -> FaultSettings:
    checkpoint = make_tiny_checkpoint(tmp_path_factory.mktemp("faults") / "checkpoint")
    return FaultSettings(
        checkpoint=checkpoint,
        service_env={"EXPRES_EMBEDDING_DIM": str(EMBED_DIM)},
        robots=4,
        warm_s=1.5,
        down_s=1.5,
        after_s=2.0,
        swaps=10,
        # Long enough on the tiny trunk (a few seconds) for the trainer to be stopped mid-job.
        job_overrides={"steps": 1500, "grad_accumulation": 1},
        demonstrations=4,
        disk_mb=8,
    )


def _explain(result: FaultResult) -> str:
    broken = [name for name, ok in result.checks.items() if not ok]
    return f"{result.scenario}: broken {broken}; figures {result.figures}"


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_fault_scenario_keeps_its_invariants(name: str, settings: FaultSettings, tmp_path: Path) -> None:
    result = SCENARIOS[name](tmp_path, settings)
    if result.skipped:
        pytest.skip(result.skipped)
    assert result.checks, "a scenario must check something"
    assert result.passed, _explain(result)
    assert result.requests > 0
