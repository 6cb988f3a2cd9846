"""Outcomes and demonstrations become experiences in the memory service, labelled as the paper says."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from expres.clients.sdk.images import frame_array
from tests.support.policy import CHUNK, INSTRUCTION, STATE_DIM, actions, png_b64, random_frame


def query(client, episode_id, step, seed=0, state=None):
    body = {
        "instruction": INSTRUCTION,
        "image": png_b64(random_frame(seed)),
        "episode_id": episode_id,
        "step_index": step,
    }
    if state is not None:
        body["state"] = state
    answer = client.post("/v1/act", json=body)
    assert answer.status_code == 200, answer.text
    return answer.json()


def test_outcome_labels_are_executed_actions_from_each_step(inference, registry, policy):
    for step in (0, 4, 8, 12):
        query(inference, "ep-1", step, seed=step, state=[0.5] * STATE_DIM)
    executed = actions(10)
    answer = inference.post(
        "/v1/episodes/ep-1/outcome", json={"success": True, "executed_actions": executed, "task": "cube"}
    )
    assert answer.status_code == 201, answer.text
    body = answer.json()
    assert body["buffer"] == "success" and body["skipped_steps"] == [12] and len(body["experience_ids"]) == 3
    stored = {
        e.step_index: e for e in registry.list_experiences(episode_id="ep-1", include_embedding=True).items
    }
    assert sorted(stored) == [0, 4, 8]
    rows = np.asarray(executed, dtype=np.float32)
    np.testing.assert_allclose(stored[0].action_chunk, rows[0:4], atol=1e-6)
    np.testing.assert_allclose(stored[4].action_chunk, rows[4:8], atol=1e-6)
    # Past the end the last executed action is repeated up to H.
    np.testing.assert_allclose(stored[8].action_chunk, rows[[8, 9, 9, 9]], atol=1e-6)
    record = stored[4]
    assert record.success and record.source == "policy" and record.placement == "success"
    assert record.task == "cube" and record.domain == "deployment" and record.state == [0.5] * STATE_DIM
    assert record.encoder_id == policy.encoder_id and record.instruction_tokens == policy.tokenize(
        INSTRUCTION
    )
    # The stored embedding is the one the served chunk was computed from.
    frame = np.asarray(Image.fromarray(random_frame(4)).resize((224, 224), Image.Resampling.BILINEAR))
    np.testing.assert_allclose(record.embedding, policy.embed(frame[None])[0], atol=1e-5)
    assert len(record.action_chunk) == CHUNK


def test_failures_go_to_the_failure_buffer(inference, registry):
    query(inference, "ep-f", 0)
    answer = inference.post(
        "/v1/episodes/ep-f/outcome",
        json={"success": False, "executed_actions": actions(3), "task": "cube", "domain": "target"},
    )
    assert answer.status_code == 201 and answer.json()["buffer"] == "failure"
    (record,) = registry.list_experiences(episode_id="ep-f").items
    assert record.placement == "failure" and not record.success and record.domain == "target"


def test_outcome_errors(inference):
    outcome = {"success": True, "executed_actions": actions(4), "task": "cube"}
    assert inference.post("/v1/episodes/nope/outcome", json=outcome).status_code == 404
    query(inference, "ep-2", 0)
    for label in ("yes", "true", 1):  # a label decides the buffer: a JSON boolean, never coerced
        answer = inference.post("/v1/episodes/ep-2/outcome", json={**outcome, "success": label})
        assert answer.status_code == 422 and "success" in answer.json()["detail"]
    bad = {**outcome, "executed_actions": [[0.0] * 6]}
    answer = inference.post("/v1/episodes/ep-2/outcome", json=bad)
    assert answer.status_code == 422 and "executed_actions" in answer.json()["detail"]
    assert inference.post("/v1/episodes/ep-2/outcome", json=outcome).status_code == 201
    duplicate = inference.post("/v1/episodes/ep-2/outcome", json=outcome)
    assert duplicate.status_code == 409 and "already reported" in duplicate.json()["detail"]
    # A finished episode's id cannot be reused for new queries.
    body = {
        "instruction": INSTRUCTION,
        "image": png_b64(random_frame(0)),
        "episode_id": "ep-2",
        "step_index": 5,
    }
    assert inference.post("/v1/act", json=body).status_code == 409


def test_outcome_with_no_labelled_step_is_422_and_keeps_the_episode(inference):
    query(inference, "ep-3", 6)
    short = {"success": True, "executed_actions": actions(3), "task": "cube"}
    answer = inference.post("/v1/episodes/ep-3/outcome", json=short)
    assert answer.status_code == 422 and "first query was at step 6" in answer.json()["detail"]
    assert (
        inference.post(
            "/v1/episodes/ep-3/outcome", json={**short, "executed_actions": actions(8)}
        ).status_code
        == 201
    )


def test_expired_episode_is_404(make_inference):
    client = make_inference(episode_ttl_s=30.0)
    now = [1000.0]
    client.app.state.service.episodes._clock = lambda: now[0]  # the cache's injected clock, advanced by hand
    query(client, "ep-old", 0)
    now[0] += 29.0
    query(client, "ep-fresh", 0)
    now[0] += 2.0
    answer = client.post(
        "/v1/episodes/ep-old/outcome", json={"success": True, "executed_actions": actions(2), "task": "t"}
    )
    assert answer.status_code == 404 and "expired" in answer.json()["detail"]
    fresh = client.post(
        "/v1/episodes/ep-fresh/outcome", json={"success": True, "executed_actions": actions(2), "task": "t"}
    )
    assert fresh.status_code == 201, fresh.text


def test_demonstration_is_stored_as_successes(inference, registry, policy):
    frames = [png_b64(random_frame(i)) for i in range(3)]
    demo = {
        "instruction": INSTRUCTION,
        "task": "cube",
        "frames": frames,
        "actions": actions(9),
        "step_indices": [0, 3, 6],
    }
    answer = inference.post("/v1/demonstrations", json=demo)
    assert answer.status_code == 201, answer.text
    body = answer.json()
    assert body["episode_id"].startswith("demo-") and len(body["experience_ids"]) == 3
    stored = registry.list_experiences(episode_id=body["episode_id"]).items
    assert {e.source for e in stored} == {"demonstration"} and all(e.success for e in stored)
    assert sorted(e.step_index for e in stored) == [0, 3, 6]
    named = inference.post("/v1/demonstrations", json={**demo, "episode_id": "demo-7"})
    assert named.status_code == 201 and named.json()["episode_id"] == "demo-7"
    assert inference.post("/v1/demonstrations", json={**demo, "episode_id": "demo-7"}).status_code == 409


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"step_indices": [0, 0, 1]}, "step_indices"),
        ({"step_indices": [0, 1]}, "step_indices"),
        ({"step_indices": [0, 1, 9]}, "step_indices"),
        ({"actions": actions(2)}, "frames"),
        ({"states": [[0.0] * STATE_DIM]}, "states"),
        ({"states": [[0.0] * 2] * 3}, "states.0"),
        ({"frames": ["AAAA", "xx", "yy"]}, "frames.0"),
        ({"actions": [[0.0] * 7, [float("nan")] * 7, [0.0] * 7]}, "actions"),
    ],
)
def test_bad_demonstrations_are_422(inference, change, field):
    demo = {
        "instruction": INSTRUCTION,
        "task": "cube",
        "frames": [png_b64(random_frame(i)) for i in range(3)],
        "actions": actions(3),
    }
    # Sent as text: Python's json writes NaN literals, which FastAPI parses into a float('nan').
    body = json.dumps({**demo, **change})
    answer = inference.post("/v1/demonstrations", content=body, headers={"content-type": "application/json"})
    assert answer.status_code == 422, answer.text
    assert field in answer.json()["detail"]


def _one_frame_demonstration(inference, seed: int) -> list[int]:
    demo = {
        "instruction": INSTRUCTION,
        "task": "cube",
        "frames": [png_b64(random_frame(seed))],
        "actions": actions(4),
    }
    answer = inference.post("/v1/demonstrations", json=demo)
    assert answer.status_code == 201, answer.text
    return answer.json()["experience_ids"]


def _served_frame(seed: int) -> np.ndarray:
    return np.asarray(Image.fromarray(random_frame(seed)).resize((224, 224), Image.Resampling.BILINEAR))


def test_the_memory_keeps_each_experiences_frame_as_the_encoder_took_it(inference, registry, policy):
    for step in (0, 4):
        query(inference, "ep-frames", step, seed=step)
    inference.post(
        "/v1/episodes/ep-frames/outcome",
        json={"success": False, "executed_actions": actions(8), "task": "cube"},
    )
    demo_ids = _one_frame_demonstration(inference, seed=7)
    stored = registry.list_experiences(episode_id="ep-frames", include_embedding=True).items
    answer = registry.frames([e.id for e in stored] + demo_ids)
    assert answer.missing == []
    kept = {f.id: frame_array(f.frame) for f in answer.frames}
    for experience in stored:
        expected = policy.encoder_frames(_served_frame(experience.step_index)[None])[0]
        np.testing.assert_array_equal(kept[experience.id], expected)
        # What the encoder makes of the kept frame is the stored embedding: training sees serving's input.
        np.testing.assert_allclose(
            policy.embed(kept[experience.id][None])[0], experience.embedding, atol=1e-5
        )
    np.testing.assert_array_equal(kept[demo_ids[0]], policy.encoder_frames(_served_frame(7)[None])[0])
    assert registry.stats().frames == 3


@pytest.mark.parametrize(
    ("keep", "robot", "demonstration"), [("demonstrations", False, True), ("none", False, False)]
)
def test_keep_frames_says_whose_frames_the_memory_keeps(make_inference, registry, keep, robot, demonstration):
    inference = make_inference(keep_frames=keep)
    query(inference, "ep-kept", 0)
    inference.post(
        "/v1/episodes/ep-kept/outcome", json={"success": True, "executed_actions": actions(4), "task": "cube"}
    )
    demo_ids = _one_frame_demonstration(inference, seed=1)
    (robot_id,) = [e.id for e in registry.list_experiences(episode_id="ep-kept").items]
    answer = registry.frames([robot_id, *demo_ids])
    kept = {f.id for f in answer.frames}
    assert (robot_id in kept) == robot and (demo_ids[0] in kept) == demonstration
