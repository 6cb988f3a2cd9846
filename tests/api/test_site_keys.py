"""Robot keys bound to a site: such a robot acts, reports and demonstrates for its site only, and reads
only its site's jobs and adapters, on the inference service and on the memory alike; bindings change
without a restart, and only robot keys are bound."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import json_numpy
import pytest
from fastapi.testclient import TestClient

from expres.clients.cli import main as expres
from expres.clients.sdk import MemoryClient
from expres.clients.sdk import cli as keys_cli
from expres.clients.sdk.errors import ValidationFailed
from expres.clients.sdk.testing import in_process_client
from expres.schemas.auth import KeyUpdate
from expres.services.policy.embedded import load_policy
from tests.support.keyed_stack import ADMIN_KEY, bearer, keyed_stack
from tests.support.policy import (
    INSTRUCTION,
    actions,
    adapter_metadata,
    png_b64,
    random_frame,
    write_lora_adapter,
)

KITCHEN, LAB = "kitchen", "lab"


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    with keyed_stack(tmp_path_factory.mktemp("site-keys")) as services:
        admin: MemoryClient = services["admin"]
        services["arm"] = admin.create_key("arm-kitchen", "robot", site=KITCHEN).key
        yield services


def _act(client: TestClient, key: str, **fields: Any) -> Any:
    body = {"instruction": INSTRUCTION, "image": png_b64(random_frame(1)), **fields}
    return client.post("/v1/act", headers=bearer(key), json=body)


def _refused(answer: Any, field: str) -> str:
    assert answer.status_code == 403, answer.text
    body = answer.json()
    assert [e["field"] for e in body["errors"]] == [field]
    return str(body["detail"])


def test_a_bound_robot_acts_reports_and_demonstrates_for_its_site_only(stack: dict[str, Any]) -> None:
    inference: TestClient = stack["clients"]["inference"]
    admin: MemoryClient = stack["admin"]
    arm, free_robot = stack["arm"], stack["keys"]["robot"]

    served = _act(inference, arm)
    assert served.status_code == 200, served.text
    assert served.json()["route"]["site"] == KITCHEN and served.json()["route"]["how"] == "explicit"
    assert _act(inference, arm, site=KITCHEN).status_code == 200
    detail = _refused(_act(inference, arm, site=LAB), "site")
    assert "arm-kitchen" in detail and "bound to site 'kitchen'" in detail and "'lab'" in detail

    # Its outcome goes to its site, whatever the robot leaves out; another site is refused, and nothing
    # of a refused call is stored.
    assert _act(inference, arm, episode_id="ep-k1", step_index=0).status_code == 200
    outcome = {"success": True, "executed_actions": actions(4), "task": "cube"}
    path = "/v1/episodes/ep-k1/outcome"
    _refused(inference.post(path, headers=bearer(arm), json={**outcome, "domain": LAB}), "domain")
    assert admin.list_experiences(episode_id="ep-k1").items == []
    stored = inference.post(path, headers=bearer(arm), json=outcome)
    assert stored.status_code == 201, stored.text
    assert {e.domain for e in admin.list_experiences(episode_id="ep-k1").items} == {KITCHEN}

    # Another robot's episode is not this robot's to join or to report: joining is a 409 (its step would
    # land in the other site's episode), and its outcome is answered as an unknown episode's would be.
    assert _act(inference, free_robot, episode_id="ep-l1", step_index=0, site=LAB).status_code == 200
    joined = _act(inference, arm, episode_id="ep-l1", step_index=1)
    assert joined.status_code == 409 and "in use by another robot" in joined.json()["detail"]
    hidden = inference.post("/v1/episodes/ep-l1/outcome", headers=bearer(arm), json=outcome)
    unknown = inference.post("/v1/episodes/ep-nobody/outcome", headers=bearer(arm), json=outcome)
    assert hidden.status_code == unknown.status_code == 404
    assert hidden.json()["detail"] == unknown.json()["detail"].replace("ep-nobody", "ep-l1")
    # A kitchen episode with the same kind of id, started by the bound robot, is its own.
    assert _act(inference, arm, episode_id="ep-k2", step_index=0).status_code == 200
    assert _act(inference, free_robot, episode_id="ep-k2", step_index=1, site=KITCHEN).status_code == 409
    answer = inference.post(
        "/v1/episodes/ep-l1/outcome", headers=bearer(free_robot), json={**outcome, "domain": LAB}
    )
    assert answer.status_code == 201, answer.text  # nothing of the refused calls touched it
    assert {e.domain for e in admin.list_experiences(episode_id="ep-l1").items} == {LAB}

    demonstration = {
        "instruction": INSTRUCTION,
        "frames": [png_b64(random_frame(2))],
        "actions": actions(4),
        "task": "cube",
    }
    _refused(
        inference.post("/v1/demonstrations", headers=bearer(arm), json={**demonstration, "domain": LAB}),
        "domain",
    )
    shown = inference.post("/v1/demonstrations", headers=bearer(arm), json=demonstration)
    assert shown.status_code == 201, shown.text
    episode = shown.json()["episode_id"]
    assert {e.domain for e in admin.list_experiences(episode_id=episode).items} == {KITCHEN}

    # The OpenVLA route is held to the site as well.
    body = json_numpy.dumps({"image": random_frame(3), "instruction": INSTRUCTION, "site": LAB})
    refused = inference.post(
        "/act", headers={**bearer(arm), "content-type": "application/json"}, content=body
    )
    _refused(refused, "site")
    body = json_numpy.dumps({"image": random_frame(3), "instruction": INSTRUCTION})
    assert (
        inference.post(
            "/act", headers={**bearer(arm), "content-type": "application/json"}, content=body
        ).status_code
        == 200
    )


def _jobs_and_adapters(stack: dict[str, Any], tmp_path: Path) -> dict[str, dict[str, str]]:
    """A job and an active adapter at each of the two sites, made by an operator and a service key."""
    memory: TestClient = stack["clients"]["memory"]
    inference: TestClient = stack["clients"]["inference"]
    keys = stack["keys"]
    service = MemoryClient(http_client=in_process_client(memory), api_key=keys["service"])
    policy = load_policy(stack["checkpoint"])
    made: dict[str, dict[str, str]] = {}
    for site in (KITCHEN, LAB):
        job = memory.post("/v1/jobs", headers=bearer(keys["operator"]), json={"spec": {"site": site}})
        assert job.status_code == 201, job.text
        adapter = service.upload_adapter(
            write_lora_adapter(policy, tmp_path / site), {**adapter_metadata(policy), "site": site}
        )
        activated = inference.post(f"/v1/adapters/{adapter.id}/activate", headers=bearer(keys["operator"]))
        assert activated.status_code == 200, activated.text
        made[site] = {"job": job.json()["id"], "adapter": adapter.id}
    return made


def test_a_bound_robot_reads_only_its_sites_jobs_and_adapters(stack: dict[str, Any], tmp_path: Path) -> None:
    memory: TestClient = stack["clients"]["memory"]
    inference: TestClient = stack["clients"]["inference"]
    arm, free_robot = bearer(stack["arm"]), bearer(stack["keys"]["robot"])
    made = _jobs_and_adapters(stack, tmp_path)

    # The memory.
    jobs = memory.get("/v1/jobs", headers=arm).json()
    assert {j["spec"]["site"] for j in jobs["items"]} == {KITCHEN} and jobs["total"] == len(jobs["items"])
    assert {j["spec"]["site"] for j in memory.get("/v1/jobs", headers=free_robot).json()["items"]} >= {
        KITCHEN,
        LAB,
    }
    assert (
        memory.get("/v1/jobs", headers=bearer(stack["keys"]["operator"]), params={"site": LAB}).json()[
            "items"
        ][0]["id"]
        == made[LAB]["job"]
    )
    _refused(memory.get("/v1/jobs", headers=arm, params={"site": LAB}), "query.site")
    assert memory.get(f"/v1/jobs/{made[KITCHEN]['job']}", headers=arm).status_code == 200
    hidden, unknown = (memory.get(f"/v1/jobs/{i}", headers=arm) for i in (made[LAB]["job"], "0badc0de"))
    assert hidden.status_code == unknown.status_code == 404
    assert hidden.json()["detail"] == unknown.json()["detail"].replace("0badc0de", made[LAB]["job"])
    assert memory.get(f"/v1/jobs/{made[LAB]['job']}", headers=free_robot).status_code == 200

    assert {a["site"] for a in memory.get("/v1/adapters", headers=arm).json()} == {KITCHEN}
    assert {a["site"] for a in memory.get("/v1/adapters", headers=free_robot).json()} >= {KITCHEN, LAB}
    hidden, unknown = (
        memory.get(f"/v1/adapters/{i}", headers=arm) for i in (made[LAB]["adapter"], "0badc0de")
    )
    assert hidden.status_code == unknown.status_code == 404
    assert hidden.json()["detail"] == unknown.json()["detail"].replace("0badc0de", made[LAB]["adapter"])
    assert memory.get(f"/v1/adapters/{made[KITCHEN]['adapter']}", headers=arm).status_code == 200
    active = memory.get("/v1/adapters/active", headers=arm).json()
    assert (active["site"], active["adapter"]["id"]) == (KITCHEN, made[KITCHEN]["adapter"])
    assert memory.get("/v1/adapters/active", headers=free_robot).json()["site"] == "deployment"
    _refused(memory.get("/v1/adapters/active", headers=arm, params={"site": LAB}), "query.site")
    assert [s["site"] for s in memory.get("/v1/adapters/sites", headers=arm).json()["sites"]] == [KITCHEN]
    assert {s["site"] for s in memory.get("/v1/adapters/sites", headers=free_robot).json()["sites"]} >= {
        KITCHEN,
        LAB,
    }

    # The inference service, which asks the memory with its own service key on the robot's behalf.
    adaptations = inference.get("/v1/adaptations", headers=arm).json()["items"]
    assert {j["site"] for j in adaptations} == {KITCHEN}
    assert {j["site"] for j in inference.get("/v1/adaptations", headers=free_robot).json()["items"]} >= {
        KITCHEN,
        LAB,
    }
    _refused(inference.get("/v1/adaptations", headers=arm, params={"site": LAB}), "query.site")
    hidden, unknown = (
        inference.get(f"/v1/adaptations/{i}", headers=arm) for i in (made[LAB]["job"], "0badc0de")
    )
    assert hidden.status_code == unknown.status_code == 404
    assert hidden.json()["detail"] == unknown.json()["detail"].replace("0badc0de", made[LAB]["job"])
    assert inference.get(f"/v1/adaptations/{made[KITCHEN]['job']}", headers=arm).json()["site"] == KITCHEN
    listing = inference.get("/v1/adapters", headers=arm).json()
    assert {a["site"] for a in listing["items"]} == {KITCHEN}
    assert [s["site"] for s in listing["sites"]] == [KITCHEN] and listing["active_adapter_id"] is None
    everything = inference.get("/v1/adapters", headers=free_robot).json()
    assert {s["site"] for s in everything["sites"]} >= {KITCHEN, LAB}


def test_bindings_change_without_a_restart_and_only_robots_are_bound(stack: dict[str, Any]) -> None:
    admin: MemoryClient = stack["admin"]
    memory: TestClient = stack["clients"]["memory"]
    inference: TestClient = stack["clients"]["inference"]
    key = admin.create_key("arm-roaming", "robot").key
    assert _act(inference, key, site=LAB).status_code == 200
    assert admin.bind_key("arm-roaming", KITCHEN).site == KITCHEN
    _refused(_act(inference, key, site=LAB), "site")
    # What the other services learn of the key: its site with its role.
    principal = memory.post(
        "/v1/keys/introspect", headers=bearer(stack["keys"]["service"]), json={"key": key}
    )
    assert principal.json()["principal"] == {"name": "arm-roaming", "role": "robot", "site": KITCHEN}
    assert {k.name: k.site for k in admin.list_keys().items}["arm-roaming"] == KITCHEN

    # Leaving the robot role means leaving the site, said in the same change, never implied.
    with pytest.raises(ValidationFailed, match="site"):
        admin.set_key_role("arm-roaming", "operator")
    _refused(_act(inference, key, site=LAB), "site")  # nothing changed
    changed = admin.update_key("arm-roaming", KeyUpdate(role="operator", site=None))
    assert (changed.role, changed.site) == ("operator", None)
    assert _act(inference, key, site=LAB).status_code == 200
    admin.update_key("arm-roaming", KeyUpdate(role="robot"))
    assert admin.bind_key("arm-roaming", None).site is None  # unbound: every site again

    for body in (
        {"name": "ops-k", "role": "operator", "site": KITCHEN},
        {"name": "svc-k", "role": "service", "site": KITCHEN},
    ):
        answer = memory.post("/v1/keys", headers=bearer(ADMIN_KEY), json=body)
        assert answer.status_code == 422 and [e["field"] for e in answer.json()["errors"]] == ["site"], (
            answer.text
        )
    answer = memory.patch("/v1/keys/arm-roaming", headers=bearer(ADMIN_KEY), json={})
    assert answer.status_code == 422
    answer = memory.patch("/v1/keys/arm-roaming", headers=bearer(ADMIN_KEY), json={"role": None})
    assert answer.status_code == 422 and "role" in answer.json()["detail"]
    answer = memory.post(
        "/v1/keys", headers=bearer(ADMIN_KEY), json={"name": "arm-x", "role": "robot", "site": ""}
    )
    assert answer.status_code == 422 and [e["field"] for e in answer.json()["errors"]] == ["site"]


def test_the_keys_command_creates_lists_binds_and_unbinds(
    stack: dict[str, Any], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    memory: TestClient = stack["clients"]["memory"]
    monkeypatch.setattr(
        keys_cli,
        "_client",
        lambda args: MemoryClient(http_client=in_process_client(memory), api_key=ADMIN_KEY),
    )
    assert expres(["keys", "create", "--name", "arm-cli", "--role", "robot", "--site", LAB]) == 0
    assert "bound to site 'lab'" in capsys.readouterr().out
    assert expres(["keys", "list"]) == 0
    line = next(row for row in capsys.readouterr().out.splitlines() if row.startswith("arm-cli"))
    assert line.split()[1:3] == ["robot", LAB]
    assert expres(["keys", "bind", "arm-cli", KITCHEN]) == 0
    assert "for site 'kitchen'" in capsys.readouterr().out
    assert expres(["keys", "set-role", "arm-cli", "operator"]) == 1
    assert "site" in capsys.readouterr().out
    assert expres(["keys", "set-role", "arm-cli", "operator", "--unbind"]) == 0
    assert "role operator for every site" in capsys.readouterr().out
    assert expres(["keys", "create", "--name", "ops-cli", "--role", "operator", "--site", LAB]) == 1
    assert expres(["keys", "unbind", "arm-cli"]) == 0
