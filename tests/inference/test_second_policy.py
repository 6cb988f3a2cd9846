"""The services and the trainer on a second policy backend (`tests/support/pooled_policy.py`), not the
embedded VLA: what the `Policy` and `AdaptablePolicy` seams promise. The inference service serves it and
stores its embeddings; a trainer job adapts it with the backend's own defaults; the adapter it publishes is
activated and changes what the service answers."""

from __future__ import annotations

import numpy as np

from expres.schemas.jobs import JobCreate
from expres.services.policy.protocol import AdaptablePolicy, FrameAdaptablePolicy, Policy
from expres.services.trainer.runner import run_job
from tests.support.policy import CHUNK, EMBED_DIM, INSTRUCTION, STATE_DIM, png_b64, random_frame
from tests.support.pooled_policy import PooledPolicy
from tests.support.trainer import RecordingReporter, store_episodes


def test_a_second_backend_is_served_adapted_and_hot_swapped(make_inference, registry, tmp_path):
    pooled = PooledPolicy(EMBED_DIM, CHUNK, STATE_DIM)
    assert isinstance(pooled, Policy) and isinstance(pooled, AdaptablePolicy)
    inference = make_inference(inference_policy=pooled)
    frame = png_b64(random_frame(7))
    state = [0.1] * STATE_DIM

    def act() -> dict:
        body = {"instruction": INSTRUCTION, "image": frame, "state": state, "site": "deployment"}
        answer = inference.post("/v1/act", json=body)
        assert answer.status_code == 200, answer.text
        return answer.json()

    base = act()
    assert np.asarray(base["actions"]).shape == (CHUNK, 7) and base["adapter_id"] is None
    # Served frames are embedded by the backend and stored under its encoder when the outcome arrives.
    for step in range(2):
        body = {"instruction": INSTRUCTION, "image": frame, "episode_id": "pooled-ep", "step_index": 2 * step}
        assert inference.post("/v1/act", json=body).status_code == 200
    outcome = {"success": True, "executed_actions": np.zeros((4, 7)).tolist(), "task": "cube"}
    stored = inference.post("/v1/episodes/pooled-ep/outcome", json=outcome)
    assert stored.status_code == 201, stored.text
    experience = registry.get_experience(stored.json()["experience_ids"][0], include_embedding=True)
    assert experience.encoder_id == pooled.encoder_id and len(experience.embedding) == EMBED_DIM

    # A job with the `default` preset takes the backend's own defaults (its LoRA targets, its budget).
    store_episodes(registry, pooled, successes=6, failures=3)
    # The cycle holds the served episode (the default site) and the stored ones (another): name the site.
    registry.create_job(JobCreate.model_validate({"spec": {"method": "full", "site": "deployment"}}))
    job = registry.claim_job("w", lease_s=60)
    assert job is not None
    outcome_of_job = run_job(pooled, registry, job, RecordingReporter(), tmp_path / "work")
    assert outcome_of_job.metrics["optimizer_steps"] == 30  # pooled.adaptation_defaults["steps"]
    adapter_id = outcome_of_job.result["adapter_id"]
    assert outcome_of_job.result["gate"]["passed"] is not None

    assert inference.post(f"/v1/adapters/{adapter_id}/activate").status_code == 200
    adapted = act()
    assert adapted["adapter_id"] == adapter_id
    assert not np.allclose(adapted["actions"], base["actions"])
    assert inference.post("/v1/adapters/deactivate").status_code == 200
    assert np.allclose(act()["actions"], base["actions"])


def test_a_backend_that_cannot_train_its_encoder_adapts_the_trunk_and_says_why(registry, tmp_path):
    pooled = PooledPolicy(EMBED_DIM, CHUNK, STATE_DIM)
    assert not isinstance(pooled, FrameAdaptablePolicy)
    store_episodes(registry, pooled, successes=3, failures=1, frames=True)  # type: ignore[arg-type]
    spec = {"method": "naive", "overrides": {"encoder_lr": 1e-4}}
    registry.create_job(JobCreate.model_validate({"spec": spec}))
    job = registry.claim_job("w", lease_s=60)
    assert job is not None
    reporter = RecordingReporter()
    outcome = run_job(pooled, registry, job, reporter, tmp_path / "work")
    assert reporter.values["encoder_training_skipped"] == "PooledPolicy cannot train its encoder"
    files = {f.name for f in registry.get_adapter(outcome.result["adapter_id"]).files}
    assert "encoder.safetensors" not in files
