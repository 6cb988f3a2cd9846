"""A toy `expres experiment` through live services started for the run (memory, inference, trainer as
processes on free loopback ports): one task, one episode per kind, one short adaptation per method;
then the same command again, which must resume (every unit already recorded) rather than redo."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support.processes import alive, children_of

pytestmark = [pytest.mark.integration, pytest.mark.slow]

for module in (
    "expres.services.memory.main",
    "expres.services.inference.main",
    "expres.services.trainer.cli",
    "expres.clients.sim.rollout",
):
    pytest.importorskip(module, reason=f"{module} is not importable yet")

TASK = "knock_over_can"
METHODS = "naive,full"


def _command(tmp_path: Path, run_id: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "expres.clients.cli",
        "experiment",
        "--quick",
        "--tasks",
        TASK,
        "--methods",
        METHODS,
        "--source-demos",
        "1",
        "--demos",
        "1",
        "--attempts",
        "1",
        "--eval-in",
        "1",
        "--eval-ood",
        "1",
        "--eval-source",
        "1",
        "--probes",
        "1",
        "--override",
        "epochs=1",
        "--videos",
        "1",
        "--services",
        "always",
        "--run-id",
        run_id,
        "--reports-dir",
        str(tmp_path / "reports"),
        "--state-dir",
        str(tmp_path / "runs"),
        "--no-progress",
    ]


ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1"}
ROOT = Path(__file__).parents[2]


def _experiment(tmp_path: Path, run_id: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        _command(tmp_path, run_id), capture_output=True, text=True, timeout=900, env=ENV, cwd=ROOT
    )


@pytest.mark.parametrize("moment", ["[up] memory    healthy", "[experiment] services started"])
def test_sigterm_stops_the_services_the_experiment_started(tmp_path: Path, moment: str) -> None:
    """`kill` of a running experiment is an interrupt: the services it started (each in its own session,
    so they would outlive it) are stopped, not left holding their ports and the run's data directory;
    in the middle of their start-up (the stack's __enter__, which `with` does not unwind) and after it."""
    log = tmp_path / "experiment.log"
    with open(log, "w") as out:
        process = subprocess.Popen(
            _command(tmp_path, "killed"), stdout=out, stderr=subprocess.STDOUT, text=True, env=ENV, cwd=ROOT
        )
    try:
        deadline = time.monotonic() + 300
        while moment not in log.read_text():
            assert process.poll() is None and time.monotonic() < deadline, log.read_text()[-4000:]
            time.sleep(0.05)
        services = set(children_of(process.pid))
        assert services
        process.send_signal(signal.SIGTERM)
        while process.poll() is None:  # a child spawned while the stop is under way counts too
            services |= set(children_of(process.pid))
            time.sleep(0.05)
        assert process.wait(timeout=120) == 130, log.read_text()[-4000:]
        assert not any(alive(pid) for pid in services), log.read_text()[-4000:]
        assert "interrupted; rerun with --run-id killed to resume" in log.read_text()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_toy_experiment_through_live_services_and_resume(tmp_path: Path) -> None:
    first = _experiment(tmp_path, "toy")
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-4000:]
    run_dir = tmp_path / "reports" / "toy"
    results = json.loads((run_dir / "results.json").read_text())

    models = {r["model"] for r in results["rollouts"]}
    assert models == {"base", "naive", "full"}
    for model in models:
        splits = {r["split"]: r for r in results["rollouts"] if r["model"] == model}
        assert set(splits) == {"in_distribution", "ood", "source"}
        assert splits["ood"]["domain"] == "ood_size" and splits["in_distribution"]["domain"] == "target"
    # adapted models were served by their own adapter, the base by none
    adapters = {a["model"]: a for a in results["adaptations"]}
    assert set(adapters) == {"naive", "full"}
    for model, adaptation in adapters.items():
        assert adaptation["state"] == "succeeded" and adaptation["adapter_id"]
        assert all(
            r["adapter_id"] == adaptation["adapter_id"] for r in results["rollouts"] if r["model"] == model
        )
    assert all(r["adapter_id"] is None for r in results["rollouts"] if r["model"] == "base")
    # evaluation layouts are never data layouts
    data_seeds = {d["env_seed"] for d in results["demonstrations"]} | {
        a["env_seed"] for a in results["attempts"]
    }
    assert not data_seeds & {r["env_seed"] for r in results["rollouts"]}
    # the memory was measured and returned to its step-0 contents after the seed
    assert results["memory"][0]["total"] > 0 and results["memory"][0]["archived"] == 0
    assert results["retrieval"] and results["retrieval"][0]["queries"] > 0
    ledger = [json.loads(line) for line in (run_dir / "units.jsonl").read_text().splitlines()]
    cleanup = next(e for e in ledger if e["key"] == "s0/cleanup" and e["state"] == "done")
    source_experiences = sum(
        d["experiences"] for d in results["demonstrations"] if d["key"].startswith("source/")
    )
    assert cleanup["data"]["memory_total_after"] == source_experiences

    markdown = (run_dir / "results.md").read_text()
    assert "Knock pringles can" in markdown and "Knock can (diff size)" in markdown
    assert "ExpReS (full)" in markdown and "Naive LoRA FT" in markdown
    for figure in ("learning_curve.png", "success_bars.png", "secondary.png"):
        assert (run_dir / figure).stat().st_size > 5_000
    assert list((run_dir / "videos").glob("*.mp4"))
    # The stack ran with keys per role: the audit trail names the run's operator key behind every
    # adapter change, relayed by the inference service.
    audit = json.loads((run_dir / "audit.json").read_text())
    activations = [e for e in audit if e["path"].endswith("/activate")]
    assert {e["path"].rsplit("/", 2)[-2] for e in activations} == {a["adapter_id"] for a in adapters.values()}
    assert {(re.sub(r"-\d+$", "", e["actor"]), e["role"], e["via"]) for e in audit} == {
        ("experiment-runner", "operator", "inference")
    }
    assert "audit trail" in markdown and "'experiment-runner-" in markdown

    second = _experiment(tmp_path, "toy")
    assert second.returncode == 0, second.stderr[-4000:]
    resumed = json.loads((run_dir / "results.json").read_text())
    assert len(resumed["rollouts"]) == len(results["rollouts"])
    assert [a["adapter_id"] for a in resumed["adaptations"]] == [
        a["adapter_id"] for a in results["adaptations"]
    ]
    assert len(resumed["invocations"]) == 2
    rerun_units = [json.loads(line) for line in (run_dir / "units.jsonl").read_text().splitlines()][
        len(ledger) :
    ]
    assert [e["key"] for e in rerun_units] == ["run/invocation/1"]
