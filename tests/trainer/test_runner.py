"""One adaptation job run by `run_job` against the real memory app: data, ablation switches, training,
gate, publication and cycle."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from expres.clients.sdk import APIError, Conflict
from expres.schemas.jobs import AdaptationSpec, AdapterMetadata, JobCreate
from expres.services.policy.adaptation import (
    AdaptationCancelled,
    EncoderTraining,
    score_bc,
    score_bc_per_record,
)
from expres.services.policy.job_config import job_config
from expres.services.trainer import data, gate
from expres.services.trainer.data import NoTrainingData
from expres.services.trainer.runner import run_job
from tests.support.policy import write_lora_adapter
from tests.support.trainer import FAST, RecordingReporter, store_episodes


def queued(memory, method="full", **overrides):
    job = memory.create_job(
        JobCreate.model_validate({"spec": {"method": method, "overrides": {**FAST, **overrides}}})
    )
    claimed = memory.claim_job("w", lease_s=60)
    assert claimed is not None and claimed.id == job.id
    return claimed


def test_full_adaptation_publishes_a_gated_adapter_and_advances_the_cycle(memory, policy, reporter, tmp_path):
    store_episodes(memory, policy, successes=6, failures=3)
    job = queued(memory)
    outcome = run_job(policy, memory, job, reporter, tmp_path)
    result = outcome.result
    adapter = memory.get_adapter(result["adapter_id"])
    assert adapter.job_id == job.id and adapter.method == "full"
    assert adapter.base_checkpoint_id == policy.checkpoint_id and adapter.encoder_id == policy.encoder_id
    assert {f.name for f in adapter.files} >= {"adapter_config.json", "adapter_model.safetensors"}
    # 6 success episodes >= holdout_min_episodes: 1 held out (3 experiences), 24 anchors left.
    assert reporter.values["held_out"] == 3 and reporter.values["anchors"] == 24
    gate = result["gate"]
    assert gate["passed"] and gate["sets"]["held_out"]["records"] == 3 and gate["current_adapter_id"] is None
    assert adapter.metrics["gate"] == gate and adapter.metrics["activate"] is True
    metrics = outcome.metrics
    assert metrics["batches"] == 24 and metrics["optimizer_steps"] == 12
    assert metrics["contrastive_batches"] > 0 and metrics["triplet_fraction"] is not None
    assert result["cycle"] == 0 and result["new_cycle"] == 1 and memory.stats().cycle == 1
    training = [s for s in reporter.stages if s[0] == "training"]
    assert training[-1] == ("training", 12, 12)  # optimiser steps
    assert reporter.stages[-1][0] == "publishing"


def test_a_job_rerun_after_publishing_publishes_nothing_twice(memory, policy, reporter, tmp_path):
    """The worker died after publishing and before reporting: the re-run finishes the first attempt."""
    store_episodes(memory, policy, successes=6, failures=3)
    job = queued(memory)
    first = run_job(policy, memory, job, reporter, tmp_path)
    rerun = RecordingReporter()
    again = run_job(policy, memory, job, rerun, tmp_path)
    assert again.result["adapter_id"] == first.result["adapter_id"]
    assert again.result["gate"] == first.result["gate"] and again.result["new_cycle"] == 1
    assert [a.job_id for a in memory.list_adapters()] == [job.id] and memory.stats().cycle == 1
    assert not [s for s in rerun.stages if s[0] == "training"]


def test_the_registry_refuses_a_second_adapter_of_one_job(memory, policy, reporter, tmp_path):
    store_episodes(memory, policy, successes=6, failures=3)
    job = queued(memory)
    first = run_job(policy, memory, job, reporter, tmp_path)
    adapter_dir = memory.download_adapter(first.result["adapter_id"], tmp_path / "copy")
    metadata = memory.get_adapter(first.result["adapter_id"])
    with pytest.raises(Conflict, match=first.result["adapter_id"]):
        memory.upload_adapter(
            adapter_dir,
            AdapterMetadata(
                job_id=job.id,
                base_checkpoint_id=metadata.base_checkpoint_id,
                encoder_id=metadata.encoder_id,
            ),
        )


class SpyMemory:
    """The memory client, recording the batch requests the trainer makes."""

    def __init__(self, memory):
        self._memory = memory
        self.batch_requests = []
        self.batch_responses = []

    def batches(self, request):
        self.batch_requests.append(request)
        response = self._memory.batches(request)
        self.batch_responses.append(response)
        return response

    def __getattr__(self, name):
        return getattr(self._memory, name)


@pytest.mark.parametrize(
    ("method", "retrieval", "replay", "contrastive"),
    [
        ("full", True, True, True),
        ("no_contrastive", True, True, False),
        ("no_retrieval", False, True, True),
        ("no_replay", True, False, True),
        ("naive", None, None, False),
    ],
)
def test_ablation_switches(memory, policy, reporter, tmp_path, method, retrieval, replay, contrastive):
    store_episodes(memory, policy, successes=3, failures=2)
    spy = SpyMemory(memory)
    outcome = run_job(policy, spy, queued(memory, method), reporter, tmp_path)
    if retrieval is None:
        assert spy.batch_requests == []  # naive: no memory, anchors only
    else:
        (request,) = spy.batch_requests
        assert (request.retrieval, request.replay, request.replay_cycle) == (retrieval, replay, 0)
        assert (request.n_success, request.n_failure) == (3, 2)
    assert (outcome.metrics["contrastive_batches"] > 0) == contrastive
    assert outcome.metrics["method"] == method


def test_no_replay_draws_from_the_cycle_of_the_jobs_own_data(memory, policy, reporter, tmp_path):
    # As in an ablation study: the data is stored once, then other adaptations advance the counter.
    episodes = store_episodes(memory, policy, successes=3, failures=2)
    memory.advance_cycle()
    memory.advance_cycle()
    spy = SpyMemory(memory)
    job = memory.create_job(
        JobCreate.model_validate(
            {"spec": {"method": "no_replay", "episode_ids": episodes, "overrides": FAST}}
        )
    )
    outcome = run_job(policy, spy, memory.claim_job("w"), reporter, tmp_path)
    (request,) = spy.batch_requests
    assert request.replay is False and request.replay_cycle == 0
    assert outcome.metrics["contrastive_batches"] > 0, "the job's failures were retrieved"
    assert job.id


def test_training_uses_only_the_selected_episodes(memory, policy, reporter, tmp_path):
    episodes = store_episodes(memory, policy, successes=2, failures=1)
    job = memory.create_job(
        JobCreate.model_validate({"spec": {"episode_ids": episodes[:1], "overrides": FAST}})
    )
    claimed = memory.claim_job("w")
    run_job(policy, memory, claimed, reporter, tmp_path)
    assert reporter.values["anchors"] == 3 and job.id == claimed.id


def test_earlier_cycles_form_the_forgetting_set(memory, policy, reporter, tmp_path):
    store_episodes(memory, policy, successes=2, failures=1, seed=1, task="old")
    memory.advance_cycle()
    store_episodes(memory, policy, successes=2, failures=1, seed=2)
    outcome = run_job(policy, memory, queued(memory), reporter, tmp_path)
    gate = outcome.result["gate"]
    # One of the two earlier episodes is the forgetting set (3 records), kept out of every batch.
    assert reporter.values["anchors"] == 9 and gate["sets"]["earlier"]["records"] == 3
    assert outcome.result["cycle"] == 1 and memory.stats().cycle == 2


@pytest.mark.parametrize("demo_anchors", [False, True])
def test_demo_anchors_add_the_sites_demonstrations_to_a_later_cycles_job(
    memory, policy, reporter, tmp_path, demo_anchors
):
    store_episodes(memory, policy, successes=2, failures=0, seed=1, source="demonstration")
    memory.advance_cycle()
    store_episodes(memory, policy, successes=2, failures=1, seed=2, source="policy")
    outcome = run_job(policy, memory, queued(memory, demo_anchors=demo_anchors), reporter, tmp_path)
    # The round's 3 episodes are the anchors; with demo_anchors the 2 demonstrations (6 steps) join them
    # and, being trained on, leave the forgetting set (one of the two earlier episodes without them).
    assert reporter.values["anchors"] == (15 if demo_anchors else 9)
    assert outcome.result["gate"]["sets"].get("earlier", {}).get("records", 0) == (0 if demo_anchors else 3)


@pytest.mark.parametrize(("robot_success_anchors", "anchors"), [(True, 12), (False, 6)])
def test_without_robot_success_anchors_only_demonstrations_anchor_the_job(
    memory, policy, reporter, tmp_path, robot_success_anchors, anchors
):
    store_episodes(memory, policy, successes=2, failures=0, seed=1, source="demonstration")
    store_episodes(memory, policy, successes=2, failures=1, seed=2, source="policy")
    job = queued(memory, failure_anchors=False, robot_success_anchors=robot_success_anchors)
    run_job(policy, memory, job, reporter, tmp_path)
    # 4 success episodes of 3 steps, or the 2 demonstrations alone.
    assert reporter.values["anchors"] == anchors


class GateSpy:
    """`gate.evaluate` as the runner calls it, with its arguments recorded by name."""

    def __init__(self, monkeypatch):
        self.calls = []
        real = gate.evaluate
        signature = inspect.signature(real)

        def evaluate(*args, **kwargs):
            call = signature.bind(*args, **kwargs).arguments
            if call["current_dir"] is not None:  # the runner's scratch copy is gone once the gate returns
                call["current_bc"] = {
                    name: score_bc(call["policy"], call[name], call["current_dir"])
                    for name in ("held_out", "earlier")
                    if call[name]
                }
            self.calls.append(call)
            return real(*args, **kwargs)

        monkeypatch.setattr(gate, "evaluate", evaluate)


def test_no_gate_episode_reaches_a_training_batch(memory, policy, reporter, tmp_path, monkeypatch):
    """Held-out episodes of this cycle and the earlier episodes the gate scores stay out of every batch:
    not anchors, not retrieved (k covers the whole buffer here), not replayed."""
    store_episodes(memory, policy, successes=4, failures=1, seed=1, task="old")
    memory.advance_cycle()
    store_episodes(memory, policy, successes=6, failures=3, seed=2)
    spy, gate_spy = SpyMemory(memory), GateSpy(monkeypatch)
    run_job(policy, spy, queued(memory, k=100, n_replay=3), reporter, tmp_path)
    (call,) = gate_spy.calls
    held_out, earlier = set(call["episodes"]["held_out"]), set(call["episodes"]["earlier"])
    assert len(held_out) == 1 and len(earlier) == 1  # one of 6 new, one of 4 earlier success episodes
    trained = {
        experience.episode_id
        for response in spy.batch_responses
        for batch in response.batches
        for experience in [
            batch.anchor,
            *(s.record for s in batch.successes + batch.failures + batch.replayed),
        ]
    }
    assert len(trained) == 14 - 2 and not trained & (held_out | earlier)


def test_a_later_job_is_gated_against_the_serving_adapter(memory, policy, reporter, tmp_path, monkeypatch):
    store_episodes(memory, policy, successes=4, failures=1, seed=1, task="old")
    memory.advance_cycle()
    store_episodes(memory, policy, successes=6, failures=3, seed=2)
    # The serving adapter of the job's site (its anchors are `target`'s): one that visibly moves L_BC
    # away from the base's. Another site's adapter is no comparison for this job.
    serving = memory.upload_adapter(
        write_lora_adapter(policy, tmp_path / "serving"),
        AdapterMetadata(site="target", base_checkpoint_id=policy.checkpoint_id, encoder_id=policy.encoder_id),
    ).id
    memory.activate_adapter(serving)
    elsewhere = memory.upload_adapter(
        write_lora_adapter(policy, tmp_path / "elsewhere", seed=4),
        AdapterMetadata(site="lab", base_checkpoint_id=policy.checkpoint_id, encoder_id=policy.encoder_id),
    ).id
    memory.activate_adapter(elsewhere)
    gate_spy = GateSpy(monkeypatch)
    verdict = run_job(policy, memory, queued(memory), reporter, tmp_path).result["gate"]
    assert verdict["current_adapter_id"] == serving
    (call,) = gate_spy.calls
    assert call["current_dir"] is not None and set(verdict["sets"]) == {"held_out", "earlier"}
    for name, scores in verdict["sets"].items():
        assert scores["current_bc"] == pytest.approx(call["current_bc"][name], rel=1e-6)
        assert abs(scores["current_bc"] - scores["base_bc"]) > 0.01  # the serving adapter's, not the base's


def test_warm_start_begins_from_the_sites_serving_adapter_when_its_shape_matches(
    memory, policy, reporter, tmp_path
):
    store_episodes(memory, policy, successes=3, failures=1, seed=1)
    first = run_job(policy, memory, queued(memory, warm_start=True), reporter, tmp_path)
    assert reporter.values["warm_start_skipped"] == "the site serves the base model"
    memory.activate_adapter(first.result["adapter_id"])
    store_episodes(memory, policy, successes=3, failures=1, seed=2)
    second = RecordingReporter()
    run_job(policy, memory, queued(memory, warm_start=True), second, tmp_path)
    assert second.values["warm_start_from"] == first.result["adapter_id"]
    # An adapter of another LoRA shape (rank 4) serving: a fresh LoRA, and why.
    other = memory.upload_adapter(
        write_lora_adapter(policy, tmp_path / "rank4"),
        AdapterMetadata(site="target", base_checkpoint_id=policy.checkpoint_id, encoder_id=policy.encoder_id),
    ).id
    memory.activate_adapter(other)
    store_episodes(memory, policy, successes=3, failures=1, seed=3)
    third = RecordingReporter()
    run_job(policy, memory, queued(memory, warm_start=True), third, tmp_path)
    assert third.values["warm_start_from"] is None and "differ" in third.values["warm_start_skipped"]


def test_no_data_and_cancellation(memory, policy, tmp_path):
    with pytest.raises(NoTrainingData):
        run_job(policy, memory, queued(memory), RecordingReporter(), tmp_path)
    store_episodes(memory, policy, successes=2, failures=1)
    with pytest.raises(AdaptationCancelled):
        run_job(policy, memory, queued(memory), RecordingReporter(stop_after=2), tmp_path)
    assert memory.list_adapters() == [] and memory.stats().cycle == 0  # nothing published or advanced


def test_bad_overrides_and_another_checkpoint_are_refused(memory, policy, reporter, tmp_path):
    store_episodes(memory, policy, successes=1, failures=0)
    with pytest.raises(ValueError, match="unknown setting"):
        run_job(policy, memory, queued(memory, lr=1.0), reporter, tmp_path)
    job = memory.create_job(JobCreate.model_validate({"spec": {"base_checkpoint_id": "other"}}))
    with pytest.raises(ValueError, match="adapts checkpoint other"):
        run_job(policy, memory, memory.claim_job("w2") or job, reporter, tmp_path)


def test_an_encoder_job_learns_from_the_stored_frames_and_is_gated_on_them(
    memory, policy, reporter, tmp_path
):
    store_episodes(memory, policy, successes=6, failures=2, frames=True)
    job = queued(memory, encoder_lr=1e-3)
    result = run_job(policy, memory, job, reporter, tmp_path).result
    adapter = memory.get_adapter(result["adapter_id"])
    assert "encoder.safetensors" in {f.name for f in adapter.files}
    assert reporter.values["records_with_frames"] > 0
    assert reporter.values["config"]["trainer"]["encoder_lr"] == 1e-3
    # The gate scored the candidate as it serves: the held-out successes through its own encoder.
    directory = memory.download_adapter(adapter.id, tmp_path / "published")
    held_out = data.collect(
        memory, job.spec, job_config(job.spec, None, policy.adaptation_defaults), 0
    ).held_out
    frames: dict[int, np.ndarray] = {}
    data.fetch_frames(memory, held_out, frames)
    scored = data.records(held_out, frames)
    assert len(scored) == 3 and all(r.frame is not None for r in scored)
    own = score_bc_per_record(policy, scored, directory)
    stored = score_bc_per_record(policy, [dataclasses.replace(r, frame=None) for r in scored], directory)
    assert not np.allclose(own, stored, atol=1e-4)  # the adapter's encoder changes what it scores
    assert result["gate"]["sets"]["held_out"]["candidate_bc"] == pytest.approx(own.mean(), rel=1e-5)


def test_an_encoder_job_without_stored_frames_adapts_the_trunk_and_says_why(
    memory, policy, reporter, tmp_path
):
    store_episodes(memory, policy, successes=3, failures=1)
    result = run_job(policy, memory, queued(memory, encoder_lr=1e-3), reporter, tmp_path).result
    assert (
        "no success of the batches was stored with its frame" in reporter.values["encoder_training_skipped"]
    )
    files = {f.name for f in memory.get_adapter(result["adapter_id"]).files}
    assert "encoder.safetensors" not in files


@pytest.mark.parametrize("method", ["naive", "full"])
def test_a_warm_start_from_an_encoder_adapter_needs_an_encoder_job(
    memory, policy, reporter, tmp_path, method
):
    store_episodes(memory, policy, successes=3, failures=1, frames=True, seed=1)
    first = run_job(policy, memory, queued(memory, method, encoder_lr=1e-3), reporter, tmp_path)
    memory.activate_adapter(first.result["adapter_id"])
    store_episodes(memory, policy, successes=3, failures=1, frames=True, seed=2)
    frozen = RecordingReporter()
    run_job(policy, memory, queued(memory, method, warm_start=True), frozen, tmp_path)
    assert frozen.values["warm_start_from"] is None
    assert "adapts the encoder" in frozen.values["warm_start_skipped"]
    store_episodes(memory, policy, successes=3, failures=1, frames=True, seed=3)
    learning = RecordingReporter()
    run_job(policy, memory, queued(memory, method, warm_start=True, encoder_lr=1e-3), learning, tmp_path)
    assert learning.values["warm_start_from"] == first.result["adapter_id"]


def test_the_encoder_learning_rate_is_checked():
    for bad in (0, -1e-4, 2.0, True, "fast"):
        with pytest.raises(ValueError, match="encoder_lr"):
            job_config(AdaptationSpec(overrides={"encoder_lr": bad}))
    config = job_config(AdaptationSpec(overrides={"encoder_lr": 3e-5, "encoder_augment": False}))
    assert config.encoder_training == EncoderTraining(3e-5, augmentation=None)
    assert job_config(AdaptationSpec()).encoder_training is None


@pytest.mark.parametrize("whose", ["all", "anchors"])
def test_encoder_frames_says_whose_frames_a_retrieval_job_fetches(memory, policy, whose):
    store_episodes(memory, policy, successes=4, failures=3, frames=True)
    overrides = {"encoder_lr": 1e-3, "encoder_frames": whose, "failure_anchors": False}
    spec = AdaptationSpec(method="full", overrides=overrides)
    config = job_config(spec, None, policy.adaptation_defaults)
    job_data = data.collect(memory, spec, config, 0)
    frames: dict[int, np.ndarray] = {}
    batches = data.training_batches(memory, job_data, config, policy.encoder_id, 0, frames)
    anchors = {e.id for e in job_data.anchors}
    with_frames = sum(r.frame is not None for b in batches for r in b.records)
    if whose == "anchors":
        assert set(frames) == anchors
        assert with_frames < sum(len(b.records) for b in batches)
    else:
        assert set(frames) > anchors  # the retrieved failures too
        assert with_frames == sum(len(b.records) for b in batches)


def test_an_encoder_adapter_is_gated_on_the_successes_stored_with_their_frame(
    memory, policy, reporter, tmp_path
):
    store_episodes(memory, policy, successes=6, failures=1, frames=True, seed=0)
    store_episodes(memory, policy, successes=6, failures=1, frames=False, seed=1)
    job = queued(memory, encoder_lr=1e-3, seed=1)  # seed 1 holds out one episode of each kind
    held_out = data.collect(
        memory, job.spec, job_config(job.spec, None, policy.adaptation_defaults), 0
    ).held_out
    verdict = run_job(policy, memory, job, reporter, tmp_path).result["gate"]
    assert verdict["scored_on_frames"] is True
    framed = [e for e in held_out if e.episode_id.startswith("cube-0-")]
    assert 0 < len(framed) < len(held_out)  # a held-out episode of each kind
    assert verdict["left_out_without_frame"] == len(held_out) - len(framed)
    assert verdict["sets"].get("held_out", {}).get("records", 0) == len(framed)


def test_a_frozen_encoder_candidate_is_gated_on_frames_against_an_encoder_adapter(
    memory, policy, reporter, tmp_path
):
    store_episodes(memory, policy, successes=6, failures=1, frames=True, seed=0)
    first = run_job(policy, memory, queued(memory, encoder_lr=1e-3), reporter, tmp_path).result
    memory.activate_adapter(first["adapter_id"])
    store_episodes(memory, policy, successes=6, failures=1, frames=True, seed=1)
    verdict = run_job(policy, memory, queued(memory), RecordingReporter(), tmp_path).result["gate"]
    assert verdict["current_adapter_id"] == first["adapter_id"] and verdict["scored_on_frames"] is True
    assert verdict["left_out_without_frame"] == 0


def test_a_memory_service_without_frames_leaves_the_encoder_frozen(
    memory, policy, reporter, tmp_path, monkeypatch
):
    store_episodes(memory, policy, successes=3, failures=1, frames=True)

    def before_frames(ids):  # type: ignore[no-untyped-def]
        raise APIError(status_code=405, detail="Method Not Allowed")

    monkeypatch.setattr(memory, "frames", before_frames)
    run_job(policy, memory, queued(memory, encoder_lr=1e-3), reporter, tmp_path)
    assert (
        "no success of the batches was stored with its frame" in reporter.values["encoder_training_skipped"]
    )
