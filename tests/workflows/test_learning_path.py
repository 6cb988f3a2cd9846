"""The learning path end to end on the shipped checkpoint and the simulator, in process, with the
checkpoint's own adaptation defaults:
- behaviour cloning on a few target demonstrations lowers L_BC on held-out demonstrations and raises
  closed-loop success on that task;
- the same with replayed successes of the earlier site (source) passes the forgetting gate;
- an adapter trained on the opposite actions lowers closed-loop success on the earlier site and the
  gate refuses it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from expres.schemas.jobs import AdaptationSpec  # noqa: E402
from expres.services.policy.adaptation import adapt, score_bc_per_record  # noqa: E402
from expres.services.policy.embedded import load_policy  # noqa: E402
from expres.services.policy.job_config import job_config  # noqa: E402
from expres.services.policy.records import TrainingBatch, TrainingRecord  # noqa: E402
from expres.services.trainer import gate  # noqa: E402
from expres.services.workflows.evaluation import evaluate  # noqa: E402
from expres.services.workflows.pretrain.data import EpisodeJob, collect  # noqa: E402
from expres.services.workflows.sweep import dataset_records  # noqa: E402

TASK = "push_bowl_to_glass"  # the shipped policy's weakest on `target` that demonstrations lift
DEMO_SEED = 300_000  # disjoint from pre-training (< 100000), evaluation (100000+) and the sweep (200000+)
EPISODES = 20  # closed-loop episodes per measurement: 10 left a 20-point gain to the luck of the layouts


def _episodes(policy, domain: str, count: int, seed: int) -> list[list[TrainingRecord]]:
    """Scripted-expert episodes as records, one list per successful episode."""
    config = policy.checkpoint.config
    jobs = [EpisodeJob(TASK, domain, seed + i) for i in range(count)]
    data = collect(jobs, [TASK], config.encoder.image_size, config.action.chunk_size, workers=1)
    episodes: list[list[TrainingRecord]] = [[] for _ in range(count)]
    for record, episode in zip(dataset_records(policy, data), data.episode_index.tolist(), strict=True):
        if record.success:
            episodes[episode].append(record)
    return [e for e in episodes if e]


def _successes(summary: dict) -> int:
    return int(summary["results"][TASK]["successes"])


@pytest.mark.slow
def test_adaptation_learns_from_demonstrations_and_the_gate_tells_good_from_harmful(tmp_path: Path) -> None:
    policy = load_policy()
    defaults = policy.adaptation_defaults
    assert defaults.get("steps"), "the shipped checkpoint carries tuned adaptation defaults"
    demos = _episodes(policy, "target", 12, DEMO_SEED)
    assert len(demos) >= 10, "the scripted expert should succeed on most layouts"
    train, held = demos[:-3], demos[-3:]
    held_records = [r for e in held for r in e]

    # 1. Plain behaviour cloning with the default optimiser: held-out L_BC and closed-loop success move.
    naive = job_config(AdaptationSpec(method="naive"), policy_defaults=defaults).adaptation
    cloned = adapt(
        policy, [TrainingBatch(anchor=r) for e in train for r in e], naive, output_dir=tmp_path / "bc"
    )
    change = score_bc_per_record(policy, held_records, cloned.adapter_dir) - score_bc_per_record(
        policy, held_records
    )
    assert change.mean() < -2 * change.std(ddof=1) / np.sqrt(len(change)), change.mean()
    base = _successes(evaluate([TASK], "target", EPISODES, workers=1))
    adapted = _successes(evaluate([TASK], "target", EPISODES, adapter=cloned.adapter_dir, workers=1))
    assert adapted >= base + 4, (base, adapted)  # at least 20 points

    # 2. With replay of the earlier site (as the trainer's batches carry it) the gate lets it through.
    source = _episodes(policy, "source", 7, DEMO_SEED + 100)
    replay = [r for e in source[3:] for r in e]
    earlier_episodes = source[:3]  # scored by the gate, never replayed
    earlier = [r for e in earlier_episodes for r in e]
    ids = {
        "held_out": [str(i) for i, e in enumerate(held) for _ in e],
        "earlier": [str(i) for i, e in enumerate(earlier_episodes) for _ in e],
    }
    config = job_config(AdaptationSpec(method="no_contrastive"), policy_defaults=defaults)
    rng = np.random.default_rng(0)
    n_replay = 10  # an adapter shared by both sites, as before adapters were per site, replays them
    batches = [
        TrainingBatch(anchor=r, replayed=[replay[j] for j in rng.choice(len(replay), n_replay)])
        for e in train
        for r in e
    ]
    good = adapt(policy, batches, config.adaptation, output_dir=tmp_path / "good")
    verdict = gate.evaluate(policy, good.adapter_dir, None, None, held_records, earlier, 0.05, ids)
    assert verdict["passed"], verdict["sets"]
    assert verdict["sets"]["held_out"]["regression"] < 0

    # 3. A deliberately harmful adapter: the same frames taught the opposite actions (gripper included).
    flipped = [
        TrainingBatch(anchor=TrainingRecord(r.embedding, r.instruction, -r.action_chunk, True, state=r.state))
        for e in train
        for r in e
    ]
    harmful = adapt(policy, flipped, naive, output_dir=tmp_path / "harmful")
    verdict = gate.evaluate(policy, harmful.adapter_dir, None, None, held_records, earlier, 0.05, ids)
    assert not verdict["passed"] and not verdict["sets"]["earlier"]["passed"], verdict["sets"]
    source_base = _successes(evaluate([TASK], "source", 6, workers=1))
    source_harmed = _successes(evaluate([TASK], "source", 6, adapter=harmful.adapter_dir, workers=1))
    assert source_harmed <= source_base - 3, (source_base, source_harmed)
