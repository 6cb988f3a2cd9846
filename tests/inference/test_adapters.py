"""Adapters: list, activate, deactivate, the registry poller, restore after restart, atomic swaps."""

from __future__ import annotations

import threading

import numpy as np
from PIL import Image

from expres.clients.sdk import AsyncMemoryClient, RetryPolicy
from expres.schemas.defaults import DEFAULT_SITE
from expres.services.policy.embedded import load_policy
from tests.support.policy import (
    INSTRUCTION,
    adapter_metadata,
    png_b64,
    random_frame,
    write_encoder_adapter,
    write_lora_adapter,
)

FRAME = png_b64(random_frame(42))


def act(client):
    # The default site's robot: its adapter serves (with no site the memory would route the frame).
    answer = client.post("/v1/act", json={"instruction": INSTRUCTION, "image": FRAME, "site": DEFAULT_SITE})
    assert answer.status_code == 200, answer.text
    return answer.json()


def publish(registry, policy, tmp_path, seed=0, **metadata):
    directory = write_lora_adapter(policy, tmp_path / f"adapter-{seed}", seed=seed)
    return registry.upload_adapter(directory, {**adapter_metadata(policy), **metadata}).id


def test_activate_and_deactivate(inference, registry, policy, tmp_path):
    adapter_id = publish(registry, policy, tmp_path)
    listing = inference.get("/v1/adapters").json()
    assert listing["active_adapter_id"] is None
    (info,) = listing["items"]
    assert info["id"] == adapter_id and info["compatible"] and info["gate_passed"] and not info["loaded"]
    base = act(inference)
    answer = inference.post(f"/v1/adapters/{adapter_id}/activate")
    assert answer.status_code == 200, answer.text
    assert answer.json()["active_adapter_id"] == adapter_id and answer.json()["previous_adapter_id"] is None
    adapted = act(inference)
    assert adapted["adapter_id"] == adapter_id
    assert not np.allclose(adapted["actions"], base["actions"])
    assert registry.active_adapter().adapter.id == adapter_id  # persisted in the registry
    (info,) = inference.get("/v1/adapters").json()["items"]
    assert info["active"] and info["loaded"]
    assert inference.post("/v1/adapters/deactivate").json()["previous_adapter_id"] == adapter_id
    again = act(inference)
    assert again["adapter_id"] is None and np.allclose(again["actions"], base["actions"])
    assert registry.active_adapter().adapter is None


def test_serving_is_traced_before_the_first_request_and_again_at_each_swap(
    inference, registry, policy, tmp_path
):
    # The lifespan's warm-up traced everything; a swap drops the trunk's traces and the swap rebuilds them.
    expected = ["encoder", "trunk", "trunk+state"] if policy.state_dim else ["encoder", "trunk"]
    assert policy.serving.traced_parts == expected
    adapter_id = publish(registry, policy, tmp_path)
    assert inference.post(f"/v1/adapters/{adapter_id}/activate").status_code == 200
    assert policy.serving.traced_parts == expected
    assert inference.post("/v1/adapters/deactivate").status_code == 200
    assert policy.serving.traced_parts == expected


def test_unknown_and_incompatible_adapters(inference, registry, policy, tmp_path):
    assert inference.post("/v1/adapters/nope/activate").status_code == 404
    other = publish(registry, policy, tmp_path, base_checkpoint_id="another-checkpoint")
    answer = inference.post(f"/v1/adapters/{other}/activate")
    assert answer.status_code == 409 and "another-checkpoint" in answer.json()["detail"]
    assert inference.get("/v1/adapters").json()["items"][0]["compatible"] is False
    assert act(inference)["adapter_id"] is None


def poll(client):
    return client.portal.call(client.app.state.service.adapters.poll)


def test_poller_activates_new_adapters_that_passed_the_gate(inference, registry, policy, tmp_path):
    failed = publish(
        registry, policy, tmp_path, seed=1, metrics={"gate": {"passed": False}, "activate": True}
    )
    assert poll(inference) is None and act(inference)["adapter_id"] is None
    unwanted = publish(
        registry, policy, tmp_path, seed=2, metrics={"gate": {"passed": True}, "activate": False}
    )
    assert poll(inference) is None
    passed = publish(registry, policy, tmp_path, seed=3)
    assert poll(inference) == passed and act(inference)["adapter_id"] == passed
    # An activation made elsewhere (directly in the registry) is followed too, and so is a deactivation.
    registry.activate_adapter(unwanted)
    assert poll(inference) is None and act(inference)["adapter_id"] == unwanted
    registry.deactivate_adapter()
    poll(inference)
    assert act(inference)["adapter_id"] is None
    assert failed not in (passed, unwanted)


def test_poller_runs_in_the_background(make_inference, registry, policy, tmp_path):
    client = make_inference(adapter_poll_s=0.05)
    adapter_id = publish(registry, policy, tmp_path)
    for _ in range(200):
        if act(client)["adapter_id"] == adapter_id:
            break
        threading.Event().wait(0.05)
    assert act(client)["adapter_id"] == adapter_id


def test_active_adapter_is_restored_after_restart(
    make_inference, registry, policy, tiny_checkpoint, tmp_path
):
    first = make_inference(data_dir=tmp_path / "inference")
    adapter_id = publish(registry, policy, tmp_path)
    assert first.post(f"/v1/adapters/{adapter_id}/activate").status_code == 200
    expected = act(first)["actions"]
    first.__exit__(None, None, None)
    second = make_inference(data_dir=tmp_path / "inference", inference_policy=load_policy(tiny_checkpoint))
    restored = act(second)
    assert restored["adapter_id"] == adapter_id and np.allclose(restored["actions"], expected)
    # With the memory service down it is restored from this service's own copy.
    second.__exit__(None, None, None)
    unreachable = AsyncMemoryClient("http://127.0.0.1:9", retry=RetryPolicy(max_retries=0), timeout=1.0)
    third = make_inference(
        data_dir=tmp_path / "inference",
        inference_policy=load_policy(tiny_checkpoint),
        memory_client=unreachable,
    )
    offline = act(third)
    assert offline["adapter_id"] == adapter_id and np.allclose(offline["actions"], expected)


def test_swaps_are_atomic_under_load(make_inference, registry, policy, tmp_path):
    """Requests keep flowing while the adapter flips; none fails, and every answer is exactly the
    chunk of the adapter it names (no request sees a half-applied swap)."""
    client = make_inference(max_batch_size=4, max_batch_wait_ms=2)
    adapter_id = publish(registry, policy, tmp_path)
    base = act(client)["actions"]
    client.post(f"/v1/adapters/{adapter_id}/activate")
    adapted = act(client)["actions"]
    client.post("/v1/adapters/deactivate")
    expected = {None: base, adapter_id: adapted}
    answers: list[dict] = []
    errors: list[str] = []
    stop = threading.Event()

    def hammer() -> None:
        while not stop.is_set():
            answer = client.post("/v1/act", json={"instruction": INSTRUCTION, "image": FRAME})
            if answer.status_code != 200:
                errors.append(answer.text)
            else:
                answers.append(answer.json())

    threads = [threading.Thread(target=hammer) for _ in range(4)]
    for thread in threads:
        thread.start()
    try:
        for _ in range(6):
            assert client.post(f"/v1/adapters/{adapter_id}/activate").status_code == 200
            assert client.post("/v1/adapters/deactivate").status_code == 200
    finally:
        stop.set()
        for thread in threads:
            thread.join()
    assert errors == []
    assert {answer["adapter_id"] for answer in answers} <= {None, adapter_id} and len(answers) > 10
    for answer in answers:
        np.testing.assert_allclose(answer["actions"], expected[answer["adapter_id"]], atol=1e-5)


def test_only_max_loaded_adapters_stay_in_the_policy(make_inference, registry, policy, tmp_path):
    """Each activation loads one more adapter; past the limit the least recently served are unloaded
    (never the serving one or the one before it), and an unloaded one serves again when re-activated."""
    inference = make_inference(max_loaded_adapters=2)
    ids = [publish(registry, policy, tmp_path, seed=seed) for seed in range(4)]
    outputs = {}
    for adapter_id in ids:
        assert inference.post(f"/v1/adapters/{adapter_id}/activate").status_code == 200
        outputs[adapter_id] = act(inference)["actions"]
    loaded = {item["id"] for item in inference.get("/v1/adapters").json()["items"] if item["loaded"]}
    assert loaded == set(ids[-2:])  # the serving one and the one before it
    assert inference.post(f"/v1/adapters/{ids[0]}/activate").status_code == 200  # reloaded from disk
    again = act(inference)
    assert again["adapter_id"] == ids[0] and np.allclose(again["actions"], outputs[ids[0]])
    loaded = {item["id"] for item in inference.get("/v1/adapters").json()["items"] if item["loaded"]}
    assert loaded == {ids[0], ids[-1]}


def test_an_adapter_with_its_own_encoder_serves_on_that_encoders_embedding(
    inference, registry, policy, tmp_path
):
    directory = write_encoder_adapter(policy, tmp_path / "encoder-adapter")
    adapter_id = registry.upload_adapter(directory, adapter_metadata(policy)).id
    assert inference.post(f"/v1/adapters/{adapter_id}/activate").status_code == 200
    answer = inference.post(
        "/v1/act",
        json={
            "instruction": INSTRUCTION,
            "image": FRAME,
            "site": DEFAULT_SITE,
            "episode_id": "e",
            "step_index": 0,
        },
    )
    assert answer.status_code == 200, answer.text
    assert answer.json()["adapter_id"] == adapter_id
    name = inference.app.state.service.engine._names[adapter_id]
    assert policy.adapts_encoder(name)
    frame = np.asarray(Image.fromarray(random_frame(42)).resize((224, 224), Image.Resampling.BILINEAR))
    own = policy.act_with_adapter(name, policy.embed_for(name, frame[None]), [INSTRUCTION], None)
    np.testing.assert_allclose(answer.json()["actions"], own[0], atol=1e-5)
    # What the memory keeps of the step stays in the base encoder's space.
    stored = inference.post(
        "/v1/episodes/e/outcome", json={"success": True, "executed_actions": [[0.0] * 7] * 4, "task": "cube"}
    )
    assert stored.status_code == 201, stored.text
    (experience,) = registry.list_experiences(episode_id="e", include_embedding=True).items
    np.testing.assert_allclose(experience.embedding, policy.embed(frame[None])[0], atol=1e-5)
