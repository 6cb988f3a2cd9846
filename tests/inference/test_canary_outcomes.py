"""Promotion by outcomes, end to end on both memory backends: adapters trained by the real trainer on
demonstrations posted through the service, put on canary at their site, and episodes of a small world
whose grasps hold when the served chunk reaches further than the generalist does. A harmful adapter (trained on
shuffled actions) that passes a deliberately loose offline gate is rolled back by the outcomes; one
trained on the right actions is promoted."""

from __future__ import annotations

import numpy as np
import pytest

from expres.schemas.jobs import JobCreate
from expres.services.trainer.runner import run_job
from tests.support.policy import CHUNK, INSTRUCTION, STATE_DIM, png_b64
from tests.support.trainer import RecordingReporter

LAYOUTS = 12
SITE = "kitchen"
# Layouts that look different to the pooled encoder (it averages the frame over a 4x4 grid).
FRAMES = [
    np.kron(block, np.ones((12, 12, 1))).astype(np.uint8)
    for block in np.random.default_rng(3).integers(0, 256, (LAYOUTS, 4, 4, 3))
]
REACH = 0  # the x displacement of an action
MARGIN = 0.02  # of the tiny policy's x range (its actions reach +-0.05 m per step)


def base_reach(inference):
    """How far the generalist reaches along x in its first action (the median over the layouts)."""
    values = []
    for frame in FRAMES:
        body = {"instruction": INSTRUCTION, "image": png_b64(frame), "state": [0.0] * STATE_DIM, "site": SITE}
        values.append(np.asarray(inference.post("/v1/act", json=body).json()["actions"])[0, REACH])
    return float(np.median(values))


def demonstration_chunks(reach):
    """Chunks whose every action reaches `reach` along x; the other dimensions vary per layout."""
    rng = np.random.default_rng(5)
    chunks = []
    for _ in range(LAYOUTS):
        chunk = rng.uniform(-0.5, 0.5, size=(CHUNK, 7))
        chunk[:, REACH] = reach
        chunks.append(chunk)
    return chunks


def succeeds(chunk, base, rng):
    """The site's world: its objects sit further along x than the generalist reaches. The grasp holds 95%
    of the time when the first action reaches MARGIN or more beyond the base's, 5% MARGIN or more short
    of it, half the time in between (where the base itself is)."""
    reach = chunk[0, REACH]
    probability = 0.95 if reach >= base + MARGIN else 0.05 if reach <= base - MARGIN else 0.5
    return bool(rng.random() < probability)


@pytest.fixture(autouse=True, params=["sqlite", "postgresql"])
def backend(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """The memory service's backend (autouse: set before the memory app of the test starts)."""
    monkeypatch.delenv("EXPRES_DATABASE_URL", raising=False)
    if request.param == "postgresql":
        monkeypatch.setenv("EXPRES_DATABASE_URL", request.getfixturevalue("new_postgres_database")())
    return str(request.param)


def post_demonstrations(inference, actions_of, tag):
    ids = []
    for i in range(LAYOUTS):
        body = {
            "instruction": INSTRUCTION,
            "task": "reach",
            "domain": SITE,
            "episode_id": f"{tag}-{i}",
            "frames": [png_b64(FRAMES[i])],
            "actions": actions_of[i].tolist(),
        }
        answer = inference.post("/v1/demonstrations", json=body)
        assert answer.status_code == 201, answer.text
        ids.append(f"{tag}-{i}")
    return ids


def train(registry, policy, episode_ids, tmp_path, name):
    spec = {
        "method": "naive",
        "episode_ids": episode_ids,
        "overrides": {"steps": 300, "learning_rate": 2e-2, "gate_epsilon": 1e6},  # a gate that lets all pass
    }
    registry.create_job(JobCreate.model_validate({"spec": spec}))
    job = registry.claim_job("w", lease_s=600)
    outcome = run_job(policy, registry, job, RecordingReporter(), tmp_path / name)
    assert outcome.result["gate"]["passed"] is True
    registry.complete_job(job.id, "w", outcome.result, outcome.metrics)
    return outcome.result["adapter_id"]


def run_canary(inference, registry, base, rng, first_episode):
    """Episodes of the world until the site's canary decides; returns the decision and arm counts."""
    service = inference.app.state.service
    inference.portal.call(service.adapters.poll)  # the new adapter starts its canary
    assert registry.site_map().sites[0].canary is not None
    for episode in range(first_episode, first_episode + 400):
        layout = episode % LAYOUTS
        body = {
            "instruction": INSTRUCTION,
            "image": png_b64(FRAMES[layout]),
            "state": [0.0] * STATE_DIM,
            "site": SITE,
            "episode_id": f"ep-{episode}",
            "step_index": 0,
        }
        answer = inference.post("/v1/act", json=body)
        assert answer.status_code == 200, answer.text
        chunk = np.asarray(answer.json()["actions"])
        success = succeeds(chunk, base, rng)
        outcome = {"success": success, "executed_actions": chunk.tolist(), "task": "reach", "domain": SITE}
        assert inference.post(f"/v1/episodes/ep-{episode}/outcome", json=outcome).status_code == 201
        site = registry.site_map().sites[0]
        if site.canary is None:
            return site, episode + 1
    raise AssertionError("the canary never decided")


def test_a_harmful_adapter_is_rolled_back_and_a_better_one_promoted(
    make_inference, registry, policy, tmp_path
):
    inference = make_inference(
        canary=True,
        canary_min_episodes=12,
        canary_max_episodes=60,
        auto_adapt=False,  # the test queues every job
    )
    base = base_reach(inference)
    expert = demonstration_chunks(base + 0.7)  # beyond the policy's range: it learns its furthest reach
    good = post_demonstrations(inference, expert, "good")
    # The harmful adapter learns the expert's chunks with their actions shuffled across the dimensions:
    # the reach gets another dimension's command, short of the base's.
    shuffled = []
    for chunk in expert:
        mixed = chunk[:, ::-1].copy()
        mixed[:, REACH] = base - 0.7
        shuffled.append(mixed)
    harmful_episodes = post_demonstrations(inference, shuffled, "shuffled")

    harmful = train(registry, policy, harmful_episodes, tmp_path, "harmful")
    rng = np.random.default_rng(11)
    site, next_episode = run_canary(inference, registry, base, rng, 0)
    canary = site.last_canary
    assert canary.candidate.adapter_id == harmful and canary.incumbent.adapter_id is None
    assert canary.decision == "rolled_back", canary
    assert site.adapter is None  # the base still serves the site

    better = train(registry, policy, good, tmp_path, "better")
    site, _ = run_canary(inference, registry, base, rng, next_episode)
    canary = site.last_canary
    assert canary.candidate.adapter_id == better and canary.decision == "promoted", canary
    assert canary.candidate.successes / canary.candidate.episodes > canary.incumbent.successes / max(
        canary.incumbent.episodes, 1
    )
    assert site.adapter.id == better
    listing = inference.get("/v1/adapters").json()
    assert {s["site"]: s["active_adapter_id"] for s in listing["sites"]} == {SITE: better}
