"""The learning path end to end on the shipped checkpoint and the simulator, in process: adapting with
the checkpoint's own defaults on a few target demonstrations lowers L_BC on held-out demonstrations and
raises closed-loop success, and an adapter trained on wrong actions both lowers closed-loop success on
an earlier site and is refused by the forgetting gate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from schemas.jobs import AdaptationSpec  # noqa: E402
from services.policy.adaptation import adapt, score_bc  # noqa: E402
from services.policy.embedded import load_policy  # noqa: E402
from services.policy.evaluation import evaluate  # noqa: E402
from services.policy.pretrain.data import EpisodeJob, collect  # noqa: E402
from services.policy.records import TrainingBatch, TrainingRecord  # noqa: E402
from services.policy.sweep import dataset_records  # noqa: E402
from services.trainer import gate  # noqa: E402
from services.trainer.job_config import job_config  # noqa: E402

TASK = "push_bowl_to_glass"
DEMO_SEED = 300_000  # disjoint from pre-training (< 100000), evaluation (100000+) and the sweep (200000+)
EPISODES = 10


def _episodes(policy, domain: str, count: int, seed: int) -> list[list[TrainingRecord]]:
    config = policy.checkpoint.config
    jobs = [EpisodeJob(TASK, domain, seed + i) for i in range(count)]
    data = collect(jobs, [TASK], config.encoder.image_size, config.action.chunk_size, workers=1)
    records = dataset_records(policy, data)
    episodes: list[list[TrainingRecord]] = [[] for _ in range(count)]
    for record, episode in zip(records, data.episode_index.tolist(), strict=True):
        if record.success:
            episodes[episode].append(record)
    return [e for e in episodes if e]


@pytest.mark.slow
def test_adaptation_lowers_held_out_bc_and_moves_closed_loop_success(tmp_path: Path) -> None:
    policy = load_policy()
    demos = _episodes(policy, "target", 8, DEMO_SEED)
    assert len(demos) >= 6, "the scripted expert should succeed on most layouts"
    train, held = demos[:-2], demos[-2:]
    held_records = [r for e in held for r in e]
    config = job_config(AdaptationSpec(method="naive"), policy_defaults=policy.adaptation_defaults)
    assert config.adaptation.steps is not None, "the shipped checkpoint carries tuned defaults"
    good = adapt(
        policy, [TrainingBatch(anchor=r) for e in train for r in e], config.adaptation, output_dir=tmp_path / "good"
    )
    assert score_bc(policy, held_records, good.adapter_dir) < score_bc(policy, held_records) - 0.1

    base = evaluate([TASK], "target", EPISODES, workers=1)["results"][TASK]["successes"]
    adapted = evaluate([TASK], "target", EPISODES, adapter=good.adapter_dir, workers=1)
    assert adapted["results"][TASK]["successes"] >= base + 3, (base, adapted["results"][TASK])

    # A deliberately harmful adapter: the same frames taught the opposite actions (gripper included).
    flipped = [
        TrainingBatch(anchor=TrainingRecord(r.embedding, r.instruction, -r.action_chunk, True, state=r.state))
        for e in train
        for r in e
    ]
    harmful = adapt(policy, flipped, config.adaptation, output_dir=tmp_path / "harmful")
    source = _episodes(policy, "source", 3, DEMO_SEED + 100)
    earlier = [r for e in source for r in e]
    ids = {"earlier": [str(i) for i, e in enumerate(source) for _ in e]}
    verdict = gate.evaluate(policy, harmful.adapter_dir, None, None, [], earlier, 0.05, ids)
    assert not verdict["passed"], verdict["sets"]
    source_base = evaluate([TASK], "source", 6, workers=1)["results"][TASK]["successes"]
    source_harmed = evaluate([TASK], "source", 6, adapter=harmful.adapter_dir, workers=1)
    assert source_harmed["results"][TASK]["successes"] <= source_base - 3
    # and the good adapter passes the same gate
    assert gate.evaluate(policy, good.adapter_dir, None, None, held_records, earlier, 0.05)["passed"]
    assert np.isfinite(good.metrics["final_loss"])
