"""Adapters per site in the inference service: several adapters served at once (one batch, each row its
own adapter), routing by the memory's vote, episodes that keep their route, canaries whose arms are
assigned per episode and whose outcomes decide."""

from __future__ import annotations

import numpy as np

from tests.support.policy import (
    INSTRUCTION,
    actions,
    adapter_metadata,
    png_b64,
    random_frame,
    write_lora_adapter,
)

KITCHEN, LAB = random_frame(1), random_frame(2)


def publish(registry, policy, tmp_path, site, seed, **metrics):
    directory = write_lora_adapter(policy, tmp_path / f"adapter-{site}-{seed}", seed=seed)
    metadata = adapter_metadata(policy)
    metadata["metrics"].update(metrics)
    return registry.upload_adapter(directory, {**metadata, "site": site}).id


def act(client, frame, **fields):
    answer = client.post("/v1/act", json={"instruction": INSTRUCTION, "image": png_b64(frame), **fields})
    assert answer.status_code == 200, answer.text
    return answer.json()


def remember(registry, policy, frame, site, episodes=3):
    """Experiences of `site` whose embeddings are the frame's: what routing votes with."""
    embedding = policy.embed(frame[None])[0].tolist()
    items = [
        {
            "embedding": embedding,
            "encoder_id": policy.encoder_id,
            "instruction": INSTRUCTION,
            "instruction_tokens": policy.tokenize(INSTRUCTION),
            "task": "cube",
            "domain": site,
            "episode_id": f"{site}-{i}",
            "step_index": 0,
            "action_chunk": actions(policy.chunk_size),
            "success": True,
            "source": "demonstration",
        }
        for i in range(episodes)
    ]
    registry.insert_experiences(items)


def test_each_site_is_served_by_its_own_adapter_in_one_batch(inference, registry, policy, tmp_path):
    kitchen = publish(registry, policy, tmp_path, "kitchen", 1)
    lab = publish(registry, policy, tmp_path, "lab", 2)
    base = act(inference, KITCHEN, site="kitchen")
    for adapter_id in (kitchen, lab):
        assert inference.post(f"/v1/adapters/{adapter_id}/activate").status_code == 200
    sites = {s["site"]: s["active_adapter_id"] for s in inference.get("/v1/adapters").json()["sites"]}
    assert sites == {"kitchen": kitchen, "lab": lab}
    at_kitchen, at_lab = act(inference, KITCHEN, site="kitchen"), act(inference, KITCHEN, site="lab")
    assert at_kitchen["adapter_id"] == kitchen and at_lab["adapter_id"] == lab
    assert at_kitchen["route"] == {
        "site": "kitchen",
        "how": "explicit",
        "margin": None,
        "similarity": None,
        "canary_arm": None,
    }
    assert not np.allclose(at_kitchen["actions"], at_lab["actions"])
    elsewhere = act(inference, KITCHEN, site="garage")  # a site with no adapter: the base
    assert elsewhere["adapter_id"] is None and np.allclose(elsewhere["actions"], base["actions"])

    # One batch of rows for three adapters computes what each computes alone.
    engine = inference.app.state.service.engine
    from expres.services.inference.engine import ActItem

    pixels = np.stack([KITCHEN] * 3)
    items = [ActItem(pixels[i], INSTRUCTION, None, a) for i, a in enumerate([kitchen, None, lab])]
    together = engine._run_batch(items)
    for item, result in zip(items, together, strict=True):
        (alone,) = engine._run_batch([item])
        assert result.adapter_id == item.adapter_id and np.array_equal(result.chunk, alone.chunk)
    inference.post("/v1/adapters/deactivate", json={"site": "kitchen"})
    assert act(inference, KITCHEN, site="kitchen")["adapter_id"] is None
    assert act(inference, KITCHEN, site="lab")["adapter_id"] == lab


def test_an_episode_without_a_site_is_routed_by_the_memory_and_keeps_its_route(
    inference, registry, policy, tmp_path
):
    kitchen = publish(registry, policy, tmp_path, "kitchen", 1)
    inference.post(f"/v1/adapters/{kitchen}/activate")
    remember(registry, policy, KITCHEN, "kitchen")
    remember(registry, policy, LAB, "lab")
    first = act(inference, KITCHEN, episode_id="ep-k", step_index=0)
    assert first["adapter_id"] == kitchen and first["route"]["how"] == "routed"
    assert first["route"]["site"] == "kitchen" and first["route"]["similarity"] > 0.99
    assert first["timing"]["route_ms"] > 0
    # Later queries of the episode keep the adapter, whatever the frame looks like now.
    later = act(inference, LAB, episode_id="ep-k", step_index=4)
    assert later["adapter_id"] == kitchen and later["route"]["site"] == "kitchen"
    lab = act(inference, LAB, episode_id="ep-l", record=False)  # a site with no adapter: its base
    assert lab["adapter_id"] is None and lab["route"]["site"] == "lab" and lab["route"]["how"] == "routed"
    one_off = act(inference, KITCHEN)  # no episode: routed on its own frame
    assert one_off["adapter_id"] == kitchen


def test_a_frame_unlike_anything_in_memory_gets_the_base(make_inference, registry, policy, tmp_path):
    inference = make_inference(routing_min_similarity=0.95)
    kitchen = publish(registry, policy, tmp_path, "kitchen", 1)
    inference.post(f"/v1/adapters/{kitchen}/activate")
    remember(registry, policy, KITCHEN, "kitchen")
    unseen = act(inference, random_frame(99), episode_id="ep-u", record=False)
    assert unseen["adapter_id"] is None and unseen["route"]["how"] == "fallback"
    assert unseen["route"]["similarity"] < 0.95
    assert act(inference, KITCHEN, episode_id="ep-k", record=False)["adapter_id"] == kitchen


def test_canary_arms_are_per_episode_and_outcomes_decide(make_inference, registry, policy, tmp_path):
    inference = make_inference(canary=True, canary_min_episodes=4, canary_max_episodes=40)
    incumbent = publish(registry, policy, tmp_path, "kitchen", 1)
    inference.post(f"/v1/adapters/{incumbent}/activate")
    candidate = publish(registry, policy, tmp_path, "kitchen", 2)  # gate passed, activation asked
    service = inference.app.state.service
    inference.portal.call(service.adapters.poll)  # a new candidate starts a canary, not an activation
    listing = inference.get("/v1/adapters").json()
    (site,) = listing["sites"]
    assert site["active_adapter_id"] == incumbent and site["canary"]["candidate"]["adapter_id"] == candidate
    # The candidate succeeds, the incumbent fails: outcomes reported per episode promote the candidate.
    arms: dict[str, int] = {}
    for i in range(40):
        episode = f"ep-{i}"
        first = act(inference, KITCHEN, site="kitchen", episode_id=episode, step_index=0)
        again = act(inference, KITCHEN, site="kitchen", episode_id=episode, step_index=0)  # a retry
        assert again["adapter_id"] == first["adapter_id"]
        arm = first["route"]["canary_arm"]
        assert arm == ("candidate" if first["adapter_id"] == candidate else "incumbent")
        arms[arm] = arms.get(arm, 0) + 1
        outcome = {
            "success": arm == "candidate",
            "executed_actions": actions(4),
            "task": "cube",
            "domain": "kitchen",
        }
        assert inference.post(f"/v1/episodes/{episode}/outcome", json=outcome).status_code == 201
        if registry.site_map().sites[0].canary is None:
            break
    decided = registry.site_map().sites[0]
    assert decided.last_canary.decision == "promoted" and decided.adapter.id == candidate
    assert min(arms.values()) >= 4
    assert (
        act(inference, KITCHEN, site="kitchen", episode_id="after", step_index=0)["adapter_id"] == candidate
    )


def test_metrics_show_each_sites_adapter_its_canary_and_the_routes(
    make_inference, registry, policy, tmp_path
):
    inference = make_inference(canary=True)
    kitchen = publish(registry, policy, tmp_path, "kitchen", 1)
    inference.post(f"/v1/adapters/{kitchen}/activate")
    candidate = publish(registry, policy, tmp_path, "kitchen", 2)
    assert inference.post(f"/v1/adapters/{candidate}/canary").status_code == 200
    remember(registry, policy, KITCHEN, "kitchen")
    act(inference, KITCHEN, episode_id="ep-m", record=False)
    act(inference, KITCHEN, site="kitchen", episode_id="ep-n", record=False)
    text = inference.get("/metrics").text
    assert f'expres_inference_site_adapter{{adapter_id="{kitchen}",site="kitchen"}} 1.0' in text
    assert 'expres_inference_canary_episodes{arm="candidate",site="kitchen"} 0.0' in text
    assert 'expres_inference_canary_p_candidate_better{site="kitchen"} 0.5' in text
    assert 'expres_inference_routes_total{how="routed"} 1.0' in text
    assert 'expres_inference_routes_total{how="explicit"} 1.0' in text
