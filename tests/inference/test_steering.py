"""Steering by the site's stored successes in the inference service: which neighbours steer, that they
move the chunk, and that steering never fails a request."""

from __future__ import annotations

import numpy as np

from expres.clients.sdk import AsyncMemoryClient, RetryPolicy
from tests.support.policy import INSTRUCTION, adapter_metadata, png_b64, random_frame, write_lora_adapter

FRAME = random_frame(5)


def remember_success(registry, policy, frame, chunk, site="kitchen", instruction=INSTRUCTION, episodes=3):
    embedding = policy.embed(frame[None])[0].tolist()
    registry.insert_experiences(
        [
            {
                "embedding": embedding,
                "encoder_id": policy.encoder_id,
                "instruction": instruction,
                "instruction_tokens": policy.tokenize(instruction),
                "task": "cube",
                "domain": site,
                "episode_id": f"{site}-{instruction[:4]}-{i}",
                "step_index": 0,
                "action_chunk": chunk,
                "success": True,
                "source": "demonstration",
            }
            for i in range(episodes)
        ]
    )


def act(client, **fields):
    body = {"instruction": INSTRUCTION, "image": png_b64(FRAME), "site": "kitchen", **fields}
    answer = client.post("/v1/act", json=body)
    assert answer.status_code == 200, answer.text
    return answer.json()


def far_chunk(policy, plain):
    """A chunk well away from what the policy answers, so steering has somewhere to go."""
    chunk = np.asarray(plain, np.float32).copy()
    chunk[:, :6] = np.where(chunk[:, :6] > 0, chunk[:, :6] - 0.04, chunk[:, :6] + 0.04)
    return chunk.round(5).tolist()


def test_the_sites_successes_pull_the_chunk_towards_theirs(make_inference, registry, policy):
    inference = make_inference(steering_weight=5.0)
    plain = act(inference)
    assert plain["steering"] is None and plain["timing"]["steer_ms"] == 0.0  # off here unless asked
    stored = far_chunk(policy, plain["actions"])
    remember_success(registry, policy, FRAME, stored)
    remember_success(registry, policy, FRAME, stored, site="lab")  # another site's: never offered
    remember_success(registry, policy, FRAME, stored, instruction="stack the cups")  # another command

    steered = act(inference, steer=True)
    info = steered["steering"]
    assert info["weight"] == 5.0
    assert len(info["neighbours"]) == 3 and all(n["similarity"] > 0.99 for n in info["neighbours"])
    assert {n["episode_id"].split("-")[0] for n in info["neighbours"]} == {"kitchen"}
    assert steered["timing"]["steer_ms"] > 0
    before = np.abs(np.asarray(plain["actions"]) - np.asarray(stored))[:, :6].mean()
    after = np.abs(np.asarray(steered["actions"]) - np.asarray(stored))[:, :6].mean()
    assert after < 0.5 * before

    metrics = inference.get("/metrics").text
    assert 'expres_inference_steering_queries_total{outcome="steered"} 1.0' in metrics
    assert act(inference, steer=False)["steering"] is None
    assert np.allclose(act(inference, steer=False)["actions"], plain["actions"])
    # Nothing of this command at this site is similar enough: offered nothing, the policy's own chunk.
    elsewhere = act(inference, steer=True, site="garage")
    assert elsewhere["steering"] == {"weight": 0.0, "neighbours": []}
    assert np.allclose(elsewhere["actions"], plain["actions"])


def report(client, episode, success, site):
    act(client, site=site, episode_id=episode, step_index=0)
    answer = client.post(
        f"/v1/episodes/{episode}/outcome",
        json={"success": success, "executed_actions": [[0.0] * 7] * 4, "task": "cube", "domain": site},
    )
    assert answer.status_code == 201, answer.text


def test_on_steers_its_sites_and_auto_steers_where_the_robot_is_failing(make_inference, registry, policy):
    plain = act(make_inference())
    remember_success(registry, policy, FRAME, far_chunk(policy, plain["actions"]), episodes=2)
    on = make_inference(steering="on", steering_sites=["kitchen"], steering_k=4)
    assert act(on)["steering"]["weight"] == 3.0
    assert act(on, site="lab")["steering"] is None  # not a steered site
    auto = make_inference(steering="auto", steering_window=4, steering_threshold=0.8)
    assert act(auto)["steering"] is None  # no outcomes yet: nothing says the site needs help
    for i, success in enumerate([True, False, True]):
        report(auto, f"k{i}", success, "kitchen")
    assert act(auto)["steering"] is None  # the window is not full
    report(auto, "k3", True, "kitchen")  # 3 of 4 succeeded: 0.75 < 0.8
    assert act(auto)["steering"]["weight"] == 3.0
    for i in range(4):
        report(auto, f"m{i}", True, "lab")  # a site the robot masters
    assert act(auto, site="lab")["steering"] is None
    assert act(auto, site="lab", steer=True)["steering"] is not None  # the request's word wins


def test_auto_leaves_a_site_alone_once_its_adapter_serves_it(make_inference, registry, policy, tmp_path):
    plain = act(make_inference())
    remember_success(registry, policy, FRAME, far_chunk(policy, plain["actions"]), episodes=2)
    auto = make_inference(steering="auto", steering_window=4, steering_threshold=0.8)
    for i in range(4):
        report(auto, f"k{i}", False, "kitchen")
    assert act(auto)["steering"]["weight"] == 3.0  # the base serves a failing site: steered
    directory = write_lora_adapter(policy, tmp_path / "adapter-kitchen", seed=3)
    adapter_id = registry.upload_adapter(directory, {**adapter_metadata(policy), "site": "kitchen"}).id
    assert auto.post(f"/v1/adapters/{adapter_id}/activate").status_code == 200
    adapted = act(auto)
    assert adapted["adapter_id"] == adapter_id and adapted["steering"] is None
    for _ in range(2):  # an episode's first query routes it, the next ones reuse its route
        in_episode = act(auto, episode_id="adapted-ep", step_index=0, record=False)
        assert in_episode["adapter_id"] == adapter_id and in_episode["steering"] is None
    assert act(auto, steer=True)["steering"]["weight"] == 3.0  # the request's word still wins


def test_steering_without_the_memory_answers_unsteered(make_inference, policy):
    down = AsyncMemoryClient("http://127.0.0.1:9", retry=RetryPolicy(max_retries=0), timeout=1.0)
    inference = make_inference(memory_client=down, steering="on")
    answer = act(inference)
    assert answer["steering"] == {"weight": 0.0, "neighbours": []}


def test_after_a_failure_steering_stops_asking_the_memory_for_a_while(make_inference, registry, policy):
    from expres.clients.sdk.errors import TransportError

    inference = make_inference(steering="on", memory_retry_after_s=60)
    steerer = inference.app.state.service.steerer
    asked: list[int] = []

    async def failing_retrieve(request):
        asked.append(1)
        raise TransportError("connection refused", method="POST", url="http://memory/v1/retrieve")

    steerer.memory.client.retrieve = failing_retrieve
    for _ in range(3):
        assert act(inference)["steering"] == {"weight": 0.0, "neighbours": []}
    assert len(asked) == 1  # a robot at several queries a second does not wait on a dead memory each time


def test_the_shipped_defaults_steer_with_the_validated_weight():
    from expres.services.inference.config import InferenceSettings

    settings = InferenceSettings()
    assert (settings.steering, settings.steering_weight, settings.steering_k) == ("auto", 3.0, 5)
    assert (settings.steering_window, settings.steering_threshold) == (10, 0.8)
    assert settings.steering_min_similarity == 0.97 and settings.steering_agreement is None


def test_a_robot_that_names_no_site_is_steered_by_the_successes_of_the_site_it_is_routed_to(
    make_inference, registry, policy
):
    # No site has an adapter: the vote still finds the site (only the very same frame passes the gate).
    inference = make_inference(steering="on", routing_min_similarity=0.99)
    plain = act(inference, site=None, steer=False)
    chunk = far_chunk(policy, plain["actions"])
    remember_success(registry, policy, FRAME, chunk, site="kitchen", episodes=3)
    remember_success(registry, policy, FRAME, chunk, site="lab", episodes=2)  # outvoted
    answer = act(inference, site=None, episode_id="robot-1", record=False)
    assert answer["route"]["site"] == "kitchen" and answer["route"]["how"] == "routed"
    assert answer["adapter_id"] is None  # the base serves: no adapter anywhere
    neighbours = answer["steering"]["neighbours"]
    assert len(neighbours) == 3 and all(n["episode_id"].startswith("kitchen") for n in neighbours)
    # Nothing similar in memory: the base by fallback, and no site's successes to steer with.
    other = act(inference, site=None, image=png_b64(random_frame(99)), steer=True)
    assert other["route"]["how"] == "fallback" and other["steering"] == {"weight": 0.0, "neighbours": []}
