"""The worker loop in the trainer app: claim, heartbeats with progress, completion, cancellation; and
the forgetting gate on its own."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from expres.clients.sdk import MemoryClient
from expres.clients.sdk.testing import in_process_client
from expres.schemas.jobs import JobCreate
from expres.services.policy.adaptation import AdaptationConfig, adapt
from expres.services.policy.records import TrainingBatch
from expres.services.trainer import gate
from expres.services.trainer.config import TrainerSettings
from expres.services.trainer.data import records
from expres.services.trainer.main import create_app
from tests.support.policy import write_lora_adapter
from tests.support.trainer import FAST, store_episodes
from tests.support.waiting import wait_for

JOB_WAIT_S = 120.0  # a job's training, on a loaded machine


@pytest.fixture
def trainer(memory_test_client, policy, tmp_path):
    settings = TrainerSettings(
        data_dir=tmp_path / "trainer", worker_id="w-test", lease_s=10, heartbeat_s=0.2, poll_s=0.05
    )
    app = create_app(
        settings,
        policy=policy,
        memory_client=MemoryClient(http_client=in_process_client(memory_test_client)),
        heartbeat_client=MemoryClient(http_client=in_process_client(memory_test_client)),
    )
    with TestClient(app) as client:
        yield client


def test_worker_runs_a_job_to_completion(trainer, memory, policy):
    store_episodes(memory, policy, successes=3, failures=2)
    job = memory.create_job(JobCreate.model_validate({"spec": {"overrides": FAST}}))
    wait_for(lambda: memory.get_job(job.id).state == "succeeded", timeout=JOB_WAIT_S)
    done = memory.get_job(job.id)
    assert done.worker_id is None or done.worker_id == "w-test"
    assert done.result["adapter_id"] in {a.id for a in memory.list_adapters()}
    assert done.progress.step == done.progress.total > 0
    assert done.metrics["cycle"] == 0 and done.metrics["triplet_fraction"] is not None
    status = trainer.get("/v1/worker").json()
    assert status["jobs_succeeded"] == 1 and status["state"] == "idle" and status["memory"] == "ok"
    assert trainer.get("/readyz").json()["checks"] == {"policy": "ok", "worker": "ok", "memory": "ok"}


def test_cancel_is_honoured_mid_job(trainer, memory, policy):
    store_episodes(memory, policy, successes=4, failures=2)
    job = memory.create_job(
        JobCreate.model_validate({"spec": {"overrides": {"epochs": 200, "grad_accumulation": 1}}})
    )
    wait_for(lambda: memory.get_job(job.id).progress.step > 0, timeout=JOB_WAIT_S)
    memory.cancel_job(job.id)
    wait_for(lambda: trainer.get("/v1/worker").json()["state"] == "idle", timeout=JOB_WAIT_S)
    assert memory.get_job(job.id).state == "cancelled"
    assert trainer.get("/v1/worker").json()["jobs_abandoned"] == 1
    assert memory.list_adapters() == [] and memory.stats().cycle == 0


def test_a_job_without_data_fails_without_retry(trainer, memory):
    job = memory.create_job(JobCreate())
    wait_for(lambda: memory.get_job(job.id).state == "failed", timeout=JOB_WAIT_S)
    failed = memory.get_job(job.id)
    assert "NoTrainingData" in failed.error and failed.attempts == 1


def test_gate_refuses_a_regression_beyond_epsilon(memory, policy, tmp_path):
    store_episodes(memory, policy, successes=3, failures=0)
    held = records(list(memory.iter_experiences(include_embedding=True)))
    # The serving adapter fits these successes well; the candidate is a random one.
    fitted = adapt(
        policy,
        [TrainingBatch(anchor=r) for r in held],
        AdaptationConfig(learning_rate=1e-2, epochs=30, grad_accumulation=1, bf16_autocast=False),
        output_dir=tmp_path / "fitted",
    ).adapter_dir
    wild = write_lora_adapter(policy, tmp_path / "wild", scale=3.0)
    verdict = gate.evaluate(policy, wild, fitted, "fitted", held, [], epsilon=0.05)
    assert not verdict["passed"] and "the current adapter stays" in verdict["reason"]
    scores = verdict["sets"]["held_out"]
    assert scores["regression"] > 0.05 and scores["current_bc"] < scores["base_bc"]
    # Against itself as the current adapter there is no regression.
    same = gate.evaluate(policy, wild, wild, "wild", held, held, epsilon=0.0)
    assert same["passed"] and same["sets"]["earlier"]["regression"] == pytest.approx(0.0, abs=1e-6)
    assert gate.evaluate(policy, wild, None, None, [], [], 0.05)["passed"]
