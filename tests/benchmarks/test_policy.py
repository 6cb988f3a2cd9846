"""`expres bench policy` on a tiny checkpoint: every figure printed as JSON."""

import json
from pathlib import Path

from expres.clients.cli import main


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
        "rotation_base_adapter_p50_ms",
        "rotation_trunk_adapter_p50_ms",
        "rotation_encoder_adapter_p50_ms",
    ):
        assert result[key] > 0
