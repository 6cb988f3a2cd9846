"""`expres bench policy`: latency of embed + act_from_embedding at batch 1 and throughput at 8 and 32,
and, in rotation, what an adapter costs the serving path: one of the trunk against one that brings its
own encoder (the engine embeds such a row twice: the base encoder's embedding for the memory, the
adapter's for its trunk)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

LATENCY_TARGET_MS = 15.0  # the policy's budget: batch-1 image -> chunk p50 on the 2-core machine
INSTRUCTION = "put the mug in the bowl"


def _timings(call: Callable[[], Any], iterations: int, warmup: int = 5) -> np.ndarray:
    for _ in range(warmup):
        call()
    out = np.empty(iterations)
    for i in range(iterations):
        start = time.perf_counter()
        call()
        out[i] = time.perf_counter() - start
    return out * 1000.0


def run_policy_benchmark(
    checkpoint: Path | None, iterations: int = 100, image_size: int = 224, seed: int = 0
) -> dict[str, Any]:
    import torch

    from expres.services.policy.embedded import load_policy

    policy = load_policy(checkpoint)
    rng = np.random.default_rng(seed)
    state_dim = policy.state_dim

    def inputs(batch: int) -> tuple[np.ndarray, list[str], np.ndarray | None]:
        images = rng.integers(0, 256, size=(batch, image_size, image_size, 3), dtype=np.uint8)
        states = rng.normal(size=(batch, state_dim)).astype(np.float32) if state_dim else None
        return images, [INSTRUCTION] * batch, states

    images, instructions, states = inputs(1)
    embedding = policy.embed(images)
    embed_ms = _timings(lambda: policy.embed(images), iterations)
    act_ms = _timings(lambda: policy.act_from_embedding(embedding, instructions, states), iterations)
    both_ms = _timings(
        lambda: policy.act_from_embedding(policy.embed(images), instructions, states), iterations
    )
    throughput: dict[str, float] = {}
    for batch in (8, 32):
        b_images, b_instructions, b_states = inputs(batch)
        ms = _timings(
            lambda: policy.act_from_embedding(policy.embed(b_images), b_instructions, b_states),  # noqa: B023
            max(10, iterations // batch * 4),
            warmup=2,
        )
        throughput[f"batch_{batch}_samples_per_s"] = float(batch / (np.median(ms) / 1000.0))
    # The same batch-1 path through the eager modules, in rotation with the traced one: what tracing buys.
    eager = load_policy(checkpoint, traced=False)
    traced_ms, eager_ms = [], []
    for _ in range(max(20, iterations // 2)):
        traced_ms.append(
            _timings(lambda: policy.act_from_embedding(policy.embed(images), instructions, states), 1, 0)[0]
        )
        eager_ms.append(
            _timings(lambda: eager.act_from_embedding(eager.embed(images), instructions, states), 1, 0)[0]
        )
    adapters = _adapter_costs(policy, images, instructions, states, max(20, iterations // 2))
    p50 = float(np.median(both_ms))
    return {
        "checkpoint_id": policy.checkpoint_id,
        "torch_threads": torch.get_num_threads(),
        "image_size": image_size,
        "iterations": iterations,
        "embed_p50_ms": float(np.median(embed_ms)),
        "act_from_embedding_p50_ms": float(np.median(act_ms)),
        "image_to_chunk_p50_ms": p50,
        "image_to_chunk_p99_ms": float(np.percentile(both_ms, 99)),
        "batch_1_samples_per_s": float(1000.0 / p50),
        "rotation_traced_p50_ms": float(np.median(traced_ms)),
        "rotation_eager_p50_ms": float(np.median(eager_ms)),
        **throughput,
        **adapters,
        "target_p50_ms": LATENCY_TARGET_MS,
        "meets_target": p50 <= LATENCY_TARGET_MS,
    }


def _adapter_costs(
    policy: Any, images: np.ndarray, instructions: list[str], states: np.ndarray | None, rounds: int
) -> dict[str, float]:
    """Batch-1 image -> chunk p50 in rotation: the base, a trunk adapter, and an adapter with its own
    encoder (the base encoder's weights, copied: the cost, not the quality)."""
    import tempfile

    from expres.services.policy.adaptation import EncoderTraining, FrameEncoder, write_random_adapter

    with tempfile.TemporaryDirectory(prefix="expres-bench-adapters-") as scratch:
        targets = list(policy.adaptation_defaults.get("target_modules") or ["q_proj", "v_proj"])
        write_random_adapter(policy, Path(scratch) / "trunk", 0, targets)
        write_random_adapter(policy, Path(scratch) / "encoder", 1, targets)
        FrameEncoder(policy, EncoderTraining(), 0).save(Path(scratch) / "encoder")
        policy.load_adapter("bench_trunk", Path(scratch) / "trunk")
        policy.load_adapter("bench_encoder", Path(scratch) / "encoder")
    calls = {
        "base": lambda: policy.act_with_adapter(None, policy.embed(images), instructions, states),
        "trunk": lambda: policy.act_with_adapter("bench_trunk", policy.embed(images), instructions, states),
        "encoder": lambda: (
            policy.embed(images),
            policy.act_with_adapter(
                "bench_encoder", policy.embed_for("bench_encoder", images), instructions, states
            ),
        ),
    }
    samples: dict[str, list[float]] = {name: [] for name in calls}
    for call in calls.values():
        _timings(call, 1, 3)  # traces each adapter's trunk before it is timed
    for _ in range(rounds):
        for name, call in calls.items():
            samples[name].append(_timings(call, 1, 0)[0])
    for name in ("bench_trunk", "bench_encoder"):
        policy.delete_adapter(name)
    return {f"rotation_{name}_adapter_p50_ms": float(np.median(v)) for name, v in samples.items()}


def format_policy_benchmark(result: dict[str, Any]) -> str:
    rows = [
        ("embed (batch 1) p50", f"{result['embed_p50_ms']:.2f} ms"),
        ("act_from_embedding (batch 1) p50", f"{result['act_from_embedding_p50_ms']:.2f} ms"),
        ("image -> chunk (batch 1) p50", f"{result['image_to_chunk_p50_ms']:.2f} ms"),
        ("image -> chunk (batch 1) p99", f"{result['image_to_chunk_p99_ms']:.2f} ms"),
        (
            "traced / eager modules, in rotation",
            f"{result['rotation_traced_p50_ms']:.2f} / {result['rotation_eager_p50_ms']:.2f} ms "
            f"({result['rotation_eager_p50_ms'] / result['rotation_traced_p50_ms']:.2f}x)",
        ),
        (
            "base / trunk adapter / own-encoder adapter, in rotation",
            f"{result['rotation_base_adapter_p50_ms']:.2f} / {result['rotation_trunk_adapter_p50_ms']:.2f} / "
            f"{result['rotation_encoder_adapter_p50_ms']:.2f} ms "
            f"({result['rotation_encoder_adapter_p50_ms'] / result['rotation_trunk_adapter_p50_ms']:.2f}x "
            "of the trunk adapter)",
        ),
        ("throughput batch 1", f"{result['batch_1_samples_per_s']:.0f} samples/s"),
        ("throughput batch 8", f"{result['batch_8_samples_per_s']:.0f} samples/s"),
        ("throughput batch 32", f"{result['batch_32_samples_per_s']:.0f} samples/s"),
        ("batch 8 / batch 1", f"{result['batch_8_samples_per_s'] / result['batch_1_samples_per_s']:.2f}x"),
        ("batch 32 / batch 1", f"{result['batch_32_samples_per_s'] / result['batch_1_samples_per_s']:.2f}x"),
        (
            f"target p50 <= {result['target_p50_ms']:.0f} ms",
            f"{'met' if result['meets_target'] else 'MISSED'} "
            f"({result['image_to_chunk_p50_ms'] / result['target_p50_ms']:.2f}x of target)",
        ),
    ]
    width = max(len(name) for name, _ in rows)
    header = f"policy {result['checkpoint_id']} | {result['image_size']}px input | {result['torch_threads']} torch threads"
    return "\n".join([header, *(f"  {name:<{width}}  {value}" for name, value in rows)])
