"""Adaptation jobs through the inference API, and the automatic trigger (paper 4.5)."""

from __future__ import annotations

from expres.schemas.jobs import JobProgress
from tests.support.policy import (
    INSTRUCTION,
    actions,
    adapter_metadata,
    png_b64,
    random_frame,
    write_lora_adapter,
)


def finish_episode(client, episode_id, success):
    body = {
        "instruction": INSTRUCTION,
        "image": png_b64(random_frame(1)),
        "episode_id": episode_id,
        "step_index": 0,
    }
    assert client.post("/v1/act", json=body).status_code == 200
    answer = client.post(
        f"/v1/episodes/{episode_id}/outcome",
        json={"success": success, "executed_actions": actions(4), "task": "cube"},
    )
    assert answer.status_code == 201, answer.text
    return answer.json()


def test_create_follow_and_cancel(inference, registry, policy):
    answer = inference.post(
        "/v1/adaptations", json={"method": "no_replay", "overrides": {"epochs": 1, "n_success": 2}}
    )
    assert answer.status_code == 202, answer.text
    job = answer.json()
    assert (
        job["state"] == "queued"
        and job["method"] == "no_replay"
        and job["overrides"] == {"epochs": 1, "n_success": 2}
    )
    assert registry.get_job(job["id"]).spec.base_checkpoint_id == policy.checkpoint_id
    assert [item["id"] for item in inference.get("/v1/adaptations").json()["items"]] == [job["id"]]
    exclusive = inference.post("/v1/adaptations", json={"exclusive": True})
    assert exclusive.status_code == 409
    cancelled = inference.delete(f"/v1/adaptations/{job['id']}")
    assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
    assert inference.delete(f"/v1/adaptations/{job['id']}").status_code == 409
    assert inference.get("/v1/adaptations/nope").status_code == 404
    assert inference.delete("/v1/adaptations/nope").status_code == 404


def test_progress_metrics_and_result_are_visible(inference, registry):
    job_id = inference.post("/v1/adaptations", json={}).json()["id"]
    claimed = registry.claim_job("worker-1", lease_s=30)
    assert claimed is not None and claimed.id == job_id
    registry.heartbeat(job_id, "worker-1", progress=JobProgress(step=3, total=12), metrics={"bc_loss": 1.5})
    running = inference.get(f"/v1/adaptations/{job_id}").json()
    assert running["state"] == "running" and running["progress"]["fraction"] == 0.25
    assert running["metrics"]["bc_loss"] == 1.5 and running["attempts"] == 1
    gate = {"passed": True, "epsilon": 0.05}
    registry.complete_job(
        job_id, "worker-1", result={"adapter_id": "abc", "gate": gate}, metrics={"triplet_fraction": 0.7}
    )
    done = inference.get(f"/v1/adaptations/{job_id}").json()
    assert done["state"] == "succeeded" and done["adapter_id"] == "abc" and done["gate"] == gate
    assert done["metrics"]["triplet_fraction"] == 0.7 and done["finished_at"] is not None


def test_bad_adaptation_requests_are_422(inference):
    unknown = inference.post("/v1/adaptations", json={"overrides": {"learning_rat": 1e-4}})
    assert unknown.status_code == 422 and "learning_rat" in unknown.json()["detail"]
    assert unknown.json()["errors"][0]["field"] == "overrides"
    invalid = inference.post("/v1/adaptations", json={"overrides": {"epochs": 0}})
    assert invalid.status_code == 422 and "epochs" in invalid.json()["detail"]
    assert inference.post("/v1/adaptations", json={"method": "magic"}).status_code == 422
    assert inference.post("/v1/adaptations", json={"overrides": {"method": "naive"}}).status_code == 422


def test_trigger_queues_one_job_when_the_window_drops_below_theta(make_inference, registry):
    client = make_inference(adapt_window=3, adapt_threshold=0.8)
    assert finish_episode(client, "s-0", True)["adaptation_job_id"] is None
    assert finish_episode(client, "f-0", False)["adaptation_job_id"] is None
    third = finish_episode(client, "f-1", False)  # window [1, 0, 0] = 0.33 < 0.8
    job_id = third["adaptation_job_id"]
    assert job_id is not None and registry.get_job(job_id).state == "queued"
    assert third["trigger"]["pending_job_id"] == job_id and third["trigger"]["outcomes_in_window"] == 0
    # While that job is pending no second one is queued, however bad things get.
    for i in range(4):
        assert finish_episode(client, f"g-{i}", False)["adaptation_job_id"] is None
    assert len(registry.list_jobs().items) == 1
    # Once it finishes, the next full bad window queues the next one.
    registry.cancel_job(job_id)
    client.portal.call(client.app.state.service.follow_pending_job)
    state = client.get("/v1/adaptation-trigger").json()
    assert (
        state["pending_job_id"] is None and state["outcomes_in_window"] == 3 and state["success_rate"] == 0.0
    )
    assert finish_episode(client, "h-0", False)["adaptation_job_id"] is not None


def test_trigger_needs_a_full_window_and_a_rate_below_theta(make_inference, registry):
    client = make_inference(adapt_window=4, adapt_threshold=0.5)
    outcomes = [False, False, True]  # three outcomes: the window is not full yet
    outcomes += [True, False]  # windows [F F T T] and [F T T F]: 0.5 is not below 0.5
    for index, success in enumerate(outcomes):
        assert finish_episode(client, f"e-{index}", success)["adaptation_job_id"] is None
    assert registry.list_jobs().items == []
    assert finish_episode(client, "e-last", False)["adaptation_job_id"] is None  # [T T F F] = 0.5
    assert finish_episode(client, "e-below", False)["adaptation_job_id"] is not None  # [T F F F] = 0.25


def test_trigger_window_restarts_when_the_serving_adapter_changes(make_inference, registry, policy, tmp_path):
    client = make_inference(adapt_window=3, adapt_threshold=0.8)
    directory = write_lora_adapter(policy, tmp_path / "adapter")
    adapter_id = registry.upload_adapter(directory, adapter_metadata(policy)).id
    for name, change in (
        ("activate", f"/v1/adapters/{adapter_id}/activate"),
        ("off", "/v1/adapters/deactivate"),
    ):
        for index in range(2):
            assert finish_episode(client, f"{name}-{index}", False)["adaptation_job_id"] is None
        assert client.get("/v1/adaptation-trigger").json()["outcomes_in_window"] == 2
        assert client.post(change).status_code == 200
        assert client.get("/v1/adaptation-trigger").json()["outcomes_in_window"] == 0
    # Had the window kept the old adapter's two failures, this third one would queue a job.
    answer = finish_episode(client, "after", False)
    assert answer["adaptation_job_id"] is None and answer["trigger"]["outcomes_in_window"] == 1
    assert registry.list_jobs().items == []


def test_trigger_can_be_switched_off(make_inference, registry):
    client = make_inference(adapt_window=2, auto_adapt=False)
    for index in range(4):
        assert finish_episode(client, f"x-{index}", False)["adaptation_job_id"] is None
    assert registry.list_jobs().items == []
    assert client.get("/v1/adaptation-trigger").json()["enabled"] is False
