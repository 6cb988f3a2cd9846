import json
from pathlib import Path

import numpy as np
import pytest

from expres.clients.cli import build_parser, main
from expres.services.policy.checkpoint import default_checkpoint_dir, read_checkpoint_config
from expres.services.policy.embedded import load_policy
from expres.services.workflows.evaluation import EvalSpec, format_summary, summarise, wilson_interval


def test_shipped_checkpoint_loads_acts_and_fits_the_size_budget():
    directory = default_checkpoint_dir()
    assert (directory / "model.safetensors").stat().st_size <= 25 * 1024 * 1024
    policy = load_policy()
    assert policy.embed_dim == 1024 and policy.action_dim == 7 and policy.chunk_size == 8
    assert policy.encoder_id == read_checkpoint_config(directory)["encoder_id"]
    image = np.random.default_rng(0).integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
    state = np.zeros(policy.state_dim, np.float32)
    chunk = policy.infer({"image": image, "instruction": "stack all the bowls", "state": state})
    assert chunk.shape == (8, 7) and np.all(np.isfinite(chunk))
    assert set(np.unique(chunk[:, 6])) <= {-1.0, 1.0}


def test_policy_commands_are_registered():
    parser = build_parser()
    assert callable(parser.parse_args(["pretrain", "--out", "x"]).func)
    args = parser.parse_args(
        ["eval", "--task", "all", "--domain", "target", "--episodes", "3", "--seed", "7", "--json"]
    )
    assert args.episodes == 3 and args.seed == 7 and args.json
    assert callable(parser.parse_args(["bench", "policy", "--json"]).func)


def test_eval_rejects_an_unknown_task(capsys):
    assert main(["eval", "--task", "juggle", "--episodes", "1"]) == 2
    assert "juggle" in capsys.readouterr().err


def test_bench_policy_prints_json_figures(capsys, tiny_checkpoint: Path):
    assert main(["bench", "policy", "--checkpoint", str(tiny_checkpoint), "--iterations", "5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in (
        "embed_p50_ms",
        "act_from_embedding_p50_ms",
        "image_to_chunk_p50_ms",
        "batch_8_samples_per_s",
        "batch_32_samples_per_s",
        "rotation_traced_p50_ms",
        "rotation_eager_p50_ms",
    ):
        assert result[key] > 0


def test_wilson_interval_hand_values():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    low, high = wilson_interval(24, 30)  # p = 0.8
    assert low == pytest.approx(0.6269, abs=1e-3) and high == pytest.approx(0.9050, abs=1e-3)


def test_summary_has_the_sim_rollout_shape():
    results = [
        {"task": "stack_bowls", "seed": 1, "success": True, "steps": 20, "queries": 5, "wall_s": 1.0},
        {"task": "stack_bowls", "seed": 2, "success": False, "steps": 100, "queries": 25, "wall_s": 3.0},
    ]
    summary = summarise(results, ["stack_bowls"], "target", 1, EvalSpec(None, None, None), 4.0)
    row = summary["results"]["stack_bowls"]
    assert summary["domain"] == "target" and summary["policy"] == "embedded"
    assert (row["successes"], row["episodes"], row["mean_steps"]) == (1, 2, 60.0)
    assert summary["overall"]["success_rate"] == 0.5
    assert "1/2" in format_summary(summary)
