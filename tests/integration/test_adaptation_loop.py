"""The three services as processes on loopback: demonstrations and outcomes in, an adaptation out,
activated and serving; and a trainer killed mid-job whose job a restarted worker finishes."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from expres.clients.supervisor import LocalStack, ServiceProcess
from tests.support.policy import EMBED_DIM, INSTRUCTION, actions, make_tiny_checkpoint, png_b64, random_frame
from tests.support.trainer import FAST
from tests.support.waiting import wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]
# Services as processes: their background work takes minutes, not seconds.
STACK_WAIT_S = 180.0
STACK_POLL_S = 0.2


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    root = tmp_path_factory.mktemp("stack")
    checkpoint = make_tiny_checkpoint(root / "checkpoint")
    env = {
        "EXPRES_CHECKPOINT": str(checkpoint),
        "EXPRES_EMBEDDING_DIM": str(EMBED_DIM),
        "EXPRES_API_KEY": "integration-key",
        "EXPRES_LEASE_S": "3",
        "EXPRES_HEARTBEAT_S": "0.3",
        "EXPRES_POLL_S": "0.2",
        "EXPRES_ADAPTER_POLL_S": "0.2",
        "EXPRES_ADAPT_WINDOW": "2",
        "EXPRES_AUTO_ADAPT_OVERRIDES": json.dumps(FAST),
    }
    with LocalStack(root, env) as local:
        local.memory.start(wait_for="/readyz")
        local.inference = local.service("inference").start(wait_for="/readyz")  # type: ignore[attr-defined]
        yield local


@pytest.fixture(scope="module")
def api(stack: LocalStack) -> Iterator[httpx.Client]:
    headers = {"Authorization": "Bearer integration-key"}
    with httpx.Client(base_url=stack.inference.url, headers=headers, timeout=30) as client:  # type: ignore[attr-defined]
        yield client


def trainer(stack: LocalStack, worker_id: str) -> ServiceProcess:
    return stack.service("trainer", EXPRES_WORKER_ID=worker_id).start(wait_for="/readyz")


@pytest.fixture(scope="module")
def worker(stack: LocalStack) -> ServiceProcess:
    """One trainer for the module (each start loads the policy): the last test kills it."""
    return trainer(stack, "worker-a")


def demonstrate(api: httpx.Client, episode_id: str, seed: int) -> None:
    frames = [png_b64(random_frame(seed * 10 + i)) for i in range(3)]
    demo = {
        "instruction": INSTRUCTION,
        "task": "cube",
        "frames": frames,
        "actions": actions(12, seed),
        "step_indices": [0, 4, 8],
        "episode_id": episode_id,
    }
    answer = api.post("/v1/demonstrations", json=demo)
    assert answer.status_code == 201, answer.text


def fail_episode(api: httpx.Client, episode_id: str) -> dict[str, Any]:
    for step in (0, 4):
        body = {
            "instruction": INSTRUCTION,
            "image": png_b64(random_frame(step)),
            "episode_id": episode_id,
            "step_index": step,
        }
        assert api.post("/v1/act", json=body).status_code == 200
    answer = api.post(
        f"/v1/episodes/{episode_id}/outcome",
        json={"success": False, "executed_actions": actions(8), "task": "cube"},
    )
    assert answer.status_code == 201, answer.text
    return answer.json()


def serving_adapter(api: httpx.Client) -> str | None:
    """What serves the default site (every experience here is of that site)."""
    body = {"instruction": INSTRUCTION, "image": png_b64(random_frame(99)), "site": "deployment"}
    answer = api.post("/v1/act", json=body)
    assert answer.status_code == 200, answer.text
    return answer.json()["adapter_id"]


def test_outcomes_trigger_an_adaptation_that_ends_up_serving(
    api: httpx.Client, worker: ServiceProcess
) -> None:
    for index in range(3):
        demonstrate(api, f"demo-{index}", index)
    assert fail_episode(api, "fail-0")["adaptation_job_id"] is None
    job_id = fail_episode(api, "fail-1")["adaptation_job_id"]  # window of 2, both failures: 0 < 0.8
    assert job_id is not None
    job = wait_for(
        lambda: (j := api.get(f"/v1/adaptations/{job_id}").json())["state"] in {"succeeded", "failed"} and j,
        timeout=STACK_WAIT_S,
        poll=STACK_POLL_S,
        what="job end",
    )
    assert job["state"] == "succeeded", job
    assert job["gate"]["passed"] and job["metrics"]["batches"] > 0 and job["progress"]["fraction"] == 1.0
    adapter_id = job["adapter_id"]

    def canary_of_site() -> Any:
        sites = api.get("/v1/adapters").json()["sites"]
        return next((s["canary"] for s in sites if s["site"] == "deployment" and s["canary"]), None)

    # A gate-passed adapter first serves as its site's canary; an operator promotes it here (its
    # outcomes would, given enough episodes).
    canary = wait_for(canary_of_site, timeout=STACK_WAIT_S, poll=STACK_POLL_S, what="canary started")
    assert canary["candidate"]["adapter_id"] == adapter_id and canary["incumbent"]["adapter_id"] is None
    assert api.post("/v1/adapters/sites/deployment/promote").status_code == 200
    wait_for(
        lambda: serving_adapter(api) == adapter_id, timeout=STACK_WAIT_S, poll=STACK_POLL_S, what="activation"
    )
    assert api.get("/v1/adapters").json()["active_adapter_id"] == adapter_id
    wait_for(
        lambda: api.get("/v1/adaptation-trigger").json()["pending_job_id"] is None,
        timeout=STACK_WAIT_S,
        poll=STACK_POLL_S,
        what="trigger released",
    )


def test_a_killed_trainer_s_job_is_finished_by_a_restarted_worker(
    stack: LocalStack, api: httpx.Client, worker: ServiceProcess
) -> None:
    for index in range(3):
        demonstrate(api, f"kill-demo-{index}", 10 + index)
    # Long enough that the kill lands mid-job even on a loaded machine (progress is reported in steps).
    overrides = {"epochs": 40, "grad_accumulation": 1}
    job = api.post(
        "/v1/adaptations", json={"episode_ids": [f"kill-demo-{i}" for i in range(3)], "overrides": overrides}
    ).json()
    wait_for(
        lambda: api.get(f"/v1/adaptations/{job['id']}").json()["progress"]["step"] > 0,
        timeout=STACK_WAIT_S,
        poll=STACK_POLL_S,
        what="training started",
    )
    worker.kill()  # SIGKILL mid-job: no handler runs, the lease just stops being renewed
    second = trainer(stack, "worker-restarted")
    done = wait_for(
        lambda: (
            (j := api.get(f"/v1/adaptations/{job['id']}").json())["state"] in {"succeeded", "failed"} and j
        ),
        timeout=300,
        poll=STACK_POLL_S,
        what="job finished on the second worker",
    )
    assert done["state"] == "succeeded", done
    assert done["attempts"] == 2 and done["adapter_id"] is not None
    with httpx.Client(base_url=second.url) as status:
        assert (
            status.get("/v1/worker", headers={"Authorization": "Bearer integration-key"}).json()[
                "jobs_succeeded"
            ]
            == 1
        )
    second.stop()
