"""The optimiser run of `adapt`: lr schedule, batch order, accumulation, AdamW, autocast, progress."""

from __future__ import annotations

import math
import random
import shutil
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch

from expres.services.policy import adaptation
from expres.services.policy.adaptation import AdaptationCancelled, AdaptationConfig, adapt
from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.lora import ADAPTER_METADATA_FILE

from .conftest import random_batches


def _lrs(learning_rate: float, warmup: int, total: int) -> list[float]:
    config = AdaptationConfig(learning_rate=learning_rate, warmup_steps=warmup)
    optimizer = SimpleNamespace(param_groups=[{}, {}])
    out = []
    for step in range(total):
        adaptation._set_lr(optimizer, config, step, total)  # type: ignore[arg-type]
        first, second = optimizer.param_groups
        assert set(first) == set(second) == {"lr"} and first["lr"] == second["lr"]
        out.append(first["lr"])
    return out


def test_lr_warms_up_linearly_then_decays_on_a_half_cosine() -> None:
    cos = math.cos
    expected = [1 / 3, 2 / 3, 1.0, 0.5 * (1 + cos(math.pi / 4)), 0.5, 0.5 * (1 + cos(3 * math.pi / 4))]
    assert _lrs(2.0, 2, 6) == pytest.approx([2.0 * v for v in expected], rel=1e-12)
    # No warm-up: cosine from the first step over all steps.
    assert _lrs(1.0, 0, 4) == pytest.approx(
        [1.0, 0.5 * (1 + cos(math.pi / 4)), 0.5, 0.5 * (1 + cos(3 * math.pi / 4))]
    )
    # A warm-up longer than the run stops one step short of its end, which gets the full rate.
    assert _lrs(1.0, 10, 4) == pytest.approx([0.25, 0.5, 0.75, 1.0], rel=1e-12)
    assert _lrs(1.0, 5, 1) == [1.0]


def _stream(n: int, passes: int, seed: int) -> list[int]:
    shuffler, stream = random.Random(seed), []
    for _ in range(passes):
        order = list(range(n))
        shuffler.shuffle(order)
        stream += order
    return stream


def test_step_groups_are_seeded_passes_cut_into_accumulation_groups() -> None:
    # epochs: 2 passes of 5 = 10 indices, groups of 4, the last one short
    config = AdaptationConfig(epochs=2, grad_accumulation=4, seed=3)
    stream = _stream(5, 2, 3)
    groups = adaptation._step_groups(5, config, config.optimizer_steps(5))
    assert groups == [stream[0:4], stream[4:8], stream[8:10]]
    # one epoch of 3 in groups of 2: two steps, the second a single batch
    config = AdaptationConfig(epochs=1, grad_accumulation=2, seed=0)
    assert adaptation._step_groups(3, config, 2) == [_stream(3, 1, 0)[0:2], _stream(3, 1, 0)[2:3]]


def test_step_groups_for_a_step_count_take_as_many_passes_as_needed() -> None:
    config = AdaptationConfig(steps=5, grad_accumulation=2, seed=1)  # 10 indices: 4 passes of 3
    stream = _stream(3, 4, 1)
    assert adaptation._step_groups(3, config, 5) == [stream[i : i + 2] for i in range(0, 10, 2)]


def _grads_at_clip(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    """Spy on the clipping call: its arguments and the gradients it is given."""
    seen: list[dict[str, Any]] = []
    real_clip = torch.nn.utils.clip_grad_norm_

    def clip(parameters: Any, max_norm: float, *args: Any, **kwargs: Any) -> torch.Tensor:
        parameters = list(parameters)
        grads = [p.grad.detach().clone() for p in parameters if p.grad is not None]
        seen.append({"grads": grads, "max_norm": max_norm, "args": args, "kwargs": kwargs})
        return real_clip(parameters, max_norm, *args, **kwargs)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", clip)
    return seen


def test_accumulated_batches_average_their_gradients(
    tiny_policy: EmbeddedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One batch twice in a step of 2 gives the gradient of that batch alone in a step of 1."""
    (batch,) = random_batches(tiny_policy, 1, seed=21)
    seen = _grads_at_clip(monkeypatch)
    common = {"steps": 1, "learning_rate": 1e-3, "bf16_autocast": False}
    adapt(
        tiny_policy,
        [batch, batch],
        AdaptationConfig(grad_accumulation=2, **common),
        output_dir=tmp_path / "a",
    )
    adapt(tiny_policy, [batch], AdaptationConfig(grad_accumulation=1, **common), output_dir=tmp_path / "b")
    twice, once = seen
    assert len(twice["grads"]) == len(once["grads"]) > 0
    assert max(float(g.abs().max()) for g in once["grads"]) > 0
    for a, b in zip(twice["grads"], once["grads"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)


def test_adamw_and_clipping_get_the_configured_settings(
    tiny_policy: EmbeddedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    optimizers: list[torch.optim.Optimizer] = []
    real_adamw = torch.optim.AdamW

    class SpyAdamW(real_adamw):  # type: ignore[misc, valid-type]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            optimizers.append(self)

    monkeypatch.setattr(torch.optim, "AdamW", SpyAdamW)
    seen = _grads_at_clip(monkeypatch)
    config = AdaptationConfig(
        steps=1,
        grad_accumulation=1,
        learning_rate=0.03,
        weight_decay=0.125,
        grad_clip_inf=0.5,
        bf16_autocast=False,
    )
    adapt(tiny_policy, random_batches(tiny_policy, 1), config, output_dir=tmp_path / "a")
    (optimizer,) = optimizers
    assert optimizer.defaults["lr"] == 0.03 and optimizer.defaults["weight_decay"] == 0.125
    params = [p for group in optimizer.param_groups for p in group["params"]]
    assert params and all(p.requires_grad for p in params)
    ((call),) = seen
    assert call["max_norm"] == 0.5
    assert call["args"] == () and call["kwargs"] == {"norm_type": math.inf}


@pytest.mark.parametrize(("bf16", "autocast"), [(False, False), (None, False), (True, True)])
def test_the_forward_runs_under_bf16_autocast_only_when_asked_on_cpu(
    tiny_policy: EmbeddedPolicy,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    bf16: bool | None,
    autocast: bool,
) -> None:
    seen: list[tuple[bool, torch.dtype]] = []
    real_forward = tiny_policy.trunk_forward

    def forward(*args: Any) -> tuple[torch.Tensor, torch.Tensor]:
        seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu")))
        return real_forward(*args)

    monkeypatch.setattr(tiny_policy, "trunk_forward", forward)
    config = AdaptationConfig(steps=1, grad_accumulation=1, bf16_autocast=bf16)
    adapt(tiny_policy, random_batches(tiny_policy, 1), config, output_dir=tmp_path / "a")
    assert seen == [(autocast, torch.bfloat16)]


def test_progress_step_losses_cancellation_and_where_the_adapter_goes(
    tiny_policy: EmbeddedPolicy, tmp_path: Path
) -> None:
    config = AdaptationConfig(epochs=1, grad_accumulation=2, learning_rate=1e-3, bf16_autocast=False)
    batches = random_batches(tiny_policy, 3, seed=22)  # steps of 2 and 1 batches
    calls: list[tuple[int, int]] = []
    polls: list[int] = []
    started = time.perf_counter()
    result = adapt(
        tiny_policy,
        batches,
        config,
        progress=lambda done, total: calls.append((done, total)),
        should_stop=lambda: polls.append(1) is None and False,
    )
    elapsed = time.perf_counter() - started
    try:
        assert calls == [(1, 2), (2, 2)] and len(polls) == 2
        losses = result.metrics["loss"]
        assert result.metrics["step_loss"] == pytest.approx([np.mean(losses[:2]), losses[2]], rel=1e-12)
        assert result.metrics["optimizer_steps"] == 2 and result.metrics["batches"] == 3
        assert 0 <= result.metrics["wall_time_s"] <= elapsed
        # No output directory: a fresh temporary one.
        assert result.adapter_dir.parent == Path(tempfile.gettempdir())
        assert result.adapter_dir.name.startswith("expres-adapter-")
        assert (result.adapter_dir / ADAPTER_METADATA_FILE).is_file()
    finally:
        shutil.rmtree(result.adapter_dir, ignore_errors=True)
    answers = iter([False, True])
    with pytest.raises(AdaptationCancelled, match="^adaptation stopped after 1 of 2 optimiser steps$"):
        adapt(tiny_policy, batches, config, should_stop=lambda: next(answers), output_dir=tmp_path / "x")
    assert not (tmp_path / "x").exists()
