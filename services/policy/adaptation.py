"""The learning core of deployment adaptation (paper 4.4-4.5, Algorithm 1 lines 4-10).

`adapt` trains a fresh PEFT LoRA adapter on a private copy of the base trunk, from stored embeddings
only, and saves it in PEFT's format. Batch construction (retrieval, replay, uniform sampling) belongs to
the memory side; this module trains on the batches it is given, and the ablations that are loss switches
live here:

  full            L_BC (anchor + retrieved successes) + lambda * L_THCL
  no_contrastive  lambda = 0                          (paper -C; retrieved successes still in L_BC)
  no_retrieval    as full; the caller samples uniformly from the buffers   (paper -R)
  no_replay       as full; the caller uses only the current cycle's data   (paper -E)
  naive           plain LoRA BC on the anchor alone, no retrieved records, no THCL

Optimiser per the paper: AdamW, lr with cosine decay, batch 1 with gradient accumulation, gradient
clipping ||grad||_inf <= 1, weight decay on the LoRA parameters (the only trainable ones), bf16 autocast
forward with fp32 parameters and gradients (on CUDA; see `bf16_autocast`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from services.policy.adapters import ADAPTER_METADATA_FILE, check_adapter_directory
from services.policy.embedded import EmbeddedPolicy
from services.policy.records import TrainingBatch, TrainingRecord, check_record
from services.policy.thcl import THCLConfig, thcl_loss
from services.policy.trunk import bc_loss

Method = Literal["full", "no_contrastive", "no_retrieval", "no_replay", "naive"]
METHODS: tuple[str, ...] = ("full", "no_contrastive", "no_retrieval", "no_replay", "naive")


class AdaptationCancelled(RuntimeError):
    """`should_stop` asked to stop; no adapter was written."""


@dataclass(frozen=True)
class AdaptationConfig:
    method: Method = "full"
    epochs: int = 2
    learning_rate: float = 2e-5
    weight_decay: float = 1e-4
    grad_accumulation: int = 8
    grad_clip_inf: float = 1.0
    contrastive_weight: float = 0.3  # lambda
    margin: float = 0.5  # THCL alpha
    threshold: float = 1.0  # THCL beta
    temperature: float = 0.1  # THCL tau
    lora_rank: int = 32
    lora_alpha: int = 16  # OpenVLA's fine-tuning recipe: alpha = min(rank, 16)
    lora_dropout: float = 0.0
    target_modules: tuple[str, ...] = ("q_proj", "v_proj")
    # None = auto: bf16 autocast on CUDA (the paper's mixed precision); fp32 on CPU, where bf16 matmuls
    # are emulated and a measured 100-batch adaptation took 1.6x longer (61 s vs 38 s) with it.
    bf16_autocast: bool | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {list(METHODS)}, got {self.method!r}")
        for name in ("epochs", "grad_accumulation", "lora_rank", "lora_alpha"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        for name in ("learning_rate", "grad_clip_inf"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("weight_decay", "contrastive_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not self.target_modules:
            raise ValueError("target_modules must name at least one module (e.g. q_proj, v_proj)")
        THCLConfig(self.margin, self.threshold, self.temperature)  # validates alpha and tau

    @property
    def effective_contrastive_weight(self) -> float:
        return 0.0 if self.method in ("no_contrastive", "naive") else self.contrastive_weight

    @property
    def uses_retrieved_records(self) -> bool:
        return self.method != "naive"

    def with_overrides(self, overrides: Mapping[str, Any]) -> AdaptationConfig:
        """A copy with per-job overrides applied; unknown names raise, listing the valid ones."""
        valid = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - valid)
        if unknown:
            raise ValueError(f"unknown adaptation setting(s) {unknown}; valid: {sorted(valid)}")
        values = dict(overrides)
        if "target_modules" in values:
            values["target_modules"] = tuple(values["target_modules"])
        return dataclasses.replace(self, **values)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class AdaptationResult:
    adapter_dir: Path
    metrics: dict[str, Any]  # losses per batch, per optimiser step, branch counts, wall time


ProgressCallback = Callable[[int, int], None]
StopCallback = Callable[[], bool]


def adapt(
    policy: EmbeddedPolicy,
    batches: Sequence[TrainingBatch],
    config: AdaptationConfig | None = None,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
    output_dir: Path | None = None,
) -> AdaptationResult:
    """Train a fresh LoRA adapter on `batches` (Algorithm 1) and save it in PEFT format.

    progress(done, total) is called after every batch; should_stop() is polled before every batch and a
    True answer raises AdaptationCancelled. The serving trunk of `policy` is never touched.
    """
    config = config or AdaptationConfig()
    if not batches:
        raise ValueError("adapt needs at least one training batch")
    _check_batches(policy, batches)
    started = time.perf_counter()
    torch.manual_seed(config.seed)
    model = _fresh_lora_trunk(policy, config)
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=config.learning_rate, weight_decay=config.weight_decay)
    total_batches = len(batches) * config.epochs
    total_steps = math.ceil(total_batches / config.grad_accumulation)
    thcl_config = THCLConfig(config.margin, config.threshold, config.temperature)
    order = list(range(len(batches)))
    shuffler = random.Random(config.seed)
    log: dict[str, list[Any]] = {"loss": [], "bc": [], "thcl": [], "branch": [], "step_loss": []}
    done = steps = 0
    pending: list[float] = []
    model.train()
    for _ in range(config.epochs):
        shuffler.shuffle(order)
        for index in order:
            if should_stop is not None and should_stop():
                raise AdaptationCancelled(f"adaptation stopped after {done} of {total_batches} batches")
            loss = _batch_loss(policy, model, batches[index], config, thcl_config, log)
            if loss.requires_grad:  # a batch of failures alone (no BC row, no THCL) teaches nothing
                (loss / config.grad_accumulation).backward()
            pending.append(float(loss.item()))
            done += 1
            if len(pending) == config.grad_accumulation or done == total_batches:
                _set_lr(optimizer, config.learning_rate, steps, total_steps)
                torch.nn.utils.clip_grad_norm_(trainable, config.grad_clip_inf, norm_type=math.inf)
                optimizer.step()
                optimizer.zero_grad(set_to_none=True)
                log["step_loss"].append(float(np.mean(pending)))
                pending.clear()
                steps += 1
            if progress is not None:
                progress(done, total_batches)
    model.eval()
    directory = (
        Path(output_dir) if output_dir is not None else Path(tempfile.mkdtemp(prefix="expres-adapter-"))
    )
    metrics = _metrics(log, steps, trainable, time.perf_counter() - started, config)
    save_adapter(model, directory, policy, config, metrics)
    return AdaptationResult(directory, metrics)


def score_bc(
    policy: EmbeddedPolicy,
    records: Sequence[TrainingRecord],
    adapter_dir: Path | None = None,
    batch_size: int = 64,
) -> float:
    """Mean L_BC over the success records, for the base trunk or the base plus the adapter in adapter_dir.

    This is the trainer's gate (paper: F(T) <= epsilon): compare the score of a new adapter with the
    current one on held-out successes, earlier tasks and domains included. Lower is better.
    """
    successes = [r for r in records if r.success]
    if not successes:
        raise ValueError("score_bc needs at least one success record")
    for i, record in enumerate(successes):
        check_record(record, policy.embed_dim, policy.chunk_size, policy.action_dim, f"records[{i}]")
    trunk: torch.nn.Module = policy.fresh_base_trunk()
    if adapter_dir is not None:
        from peft import PeftModel

        check_adapter_directory(Path(adapter_dir), policy.checkpoint_id, policy.encoder_id)
        trunk = PeftModel.from_pretrained(trunk, str(adapter_dir))
    trunk.eval()
    total = 0.0
    with torch.inference_mode():
        for start in range(0, len(successes), batch_size):
            chunk = successes[start : start + batch_size]
            logits, _ = _forward_records(policy, trunk, chunk)
            total += float(bc_loss(logits, _targets(policy, chunk), reduction="none").sum())
    return total / len(successes)


def save_adapter(
    model: Any, directory: Path, policy: EmbeddedPolicy, config: AdaptationConfig, metrics: Mapping[str, Any]
) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(directory))
    metadata = {
        "base_checkpoint_id": policy.checkpoint_id,
        "encoder_id": policy.encoder_id,
        "adaptation": config.to_dict(),
        "metrics": {k: v for k, v in metrics.items() if not isinstance(v, list)},
    }
    (directory / ADAPTER_METADATA_FILE).write_text(json.dumps(metadata, indent=2) + "\n")


def _fresh_lora_trunk(policy: EmbeddedPolicy, config: AdaptationConfig) -> Any:
    from peft import LoraConfig, get_peft_model

    trunk = policy.fresh_base_trunk()
    names = {
        name.rsplit(".", 1)[-1]
        for name, module in trunk.named_modules()
        if isinstance(module, torch.nn.Linear)
    }
    missing = sorted(set(config.target_modules) - names)
    if missing:
        raise ValueError(
            f"target_modules {missing} are not Linear layers of the trunk; choose from {sorted(names)}"
        )
    lora = LoraConfig(
        r=config.lora_rank,
        lora_alpha=config.lora_alpha,
        lora_dropout=config.lora_dropout,
        target_modules=list(config.target_modules),
        init_lora_weights="gaussian",
    )
    return get_peft_model(trunk, lora)


def _batch_loss(
    policy: EmbeddedPolicy,
    model: Any,
    batch: TrainingBatch,
    config: AdaptationConfig,
    thcl_config: THCLConfig,
    log: dict[str, list[Any]],
) -> torch.Tensor:
    retrieved = config.uses_retrieved_records
    successes = list(batch.successes) if retrieved else []
    failures = list(batch.failures) if retrieved else []
    records = [batch.anchor, *successes, *failures]
    device_type = policy.device.type
    bf16 = config.bf16_autocast if config.bf16_autocast is not None else device_type == "cuda"
    with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):
        logits, h = _forward_records(policy, model, records)
    h = h.float()
    bc_rows = [i for i, r in enumerate(records) if r.success]  # failures never enter behaviour cloning
    bc = (
        bc_loss(logits[bc_rows], _targets(policy, [records[i] for i in bc_rows]))
        if bc_rows
        else torch.zeros((), device=h.device)
    )
    loss = bc
    branch = "none"
    weight = config.effective_contrastive_weight
    if weight > 0 and batch.anchor.success and successes and failures:
        n_pos = len(successes)
        out = thcl_loss(h[0], h[1], h[1 + n_pos :], thcl_config)
        loss = bc + weight * out.loss
        branch = out.branch
        log["thcl"].append(float(out.loss.item()))
    log["loss"].append(float(loss.item()))
    log["bc"].append(float(bc.item()))
    log["branch"].append(branch)
    return loss


def _forward_records(
    policy: EmbeddedPolicy, trunk: Any, records: Sequence[TrainingRecord]
) -> tuple[torch.Tensor, torch.Tensor]:
    embeddings = np.stack([r.embedding for r in records])
    present = np.array([r.state is not None for r in records])
    states = None
    if policy.state_dim and present.any():
        states = np.stack(
            [r.state if r.state is not None else np.zeros(policy.state_dim, np.float32) for r in records]
        )
    return policy.trunk_forward(trunk, embeddings, [r.instruction for r in records], states, present)


def _targets(policy: EmbeddedPolicy, records: Sequence[TrainingRecord]) -> torch.Tensor:
    chunks = np.stack([r.action_chunk for r in records])
    bins = policy.checkpoint.action_space.target_bins(chunks)
    return torch.from_numpy(bins).to(policy.device)


def _check_batches(policy: EmbeddedPolicy, batches: Sequence[TrainingBatch]) -> None:
    for b, batch in enumerate(batches):
        if not isinstance(batch, TrainingBatch):
            raise ValueError(f"batches[{b}] must be a TrainingBatch, got {type(batch).__name__}")
        groups = (("anchor", [batch.anchor]), ("successes", batch.successes), ("failures", batch.failures))
        for group, records in groups:
            for i, record in enumerate(records):
                where = f"batches[{b}].{group}" + ("" if group == "anchor" else f"[{i}]")
                check_record(record, policy.embed_dim, policy.chunk_size, policy.action_dim, where)
                if (
                    policy.state_dim
                    and record.state is not None
                    and record.state.shape != (policy.state_dim,)
                ):
                    raise ValueError(
                        f"{where}.state must have shape ({policy.state_dim},), got {record.state.shape}"
                    )
        if any(not r.success for r in batch.successes):
            raise ValueError(f"batches[{b}].successes holds a record with success=False")
        if any(r.success for r in batch.failures):
            raise ValueError(f"batches[{b}].failures holds a record with success=True")


def _set_lr(optimizer: torch.optim.Optimizer, peak: float, step: int, total: int) -> None:
    lr = peak * 0.5 * (1.0 + math.cos(math.pi * step / max(total, 1)))
    for group in optimizer.param_groups:
        group["lr"] = lr


def _metrics(
    log: dict[str, list[Any]],
    steps: int,
    trainable: list[torch.nn.Parameter],
    wall: float,
    config: AdaptationConfig,
) -> dict[str, Any]:
    branches = log["branch"]
    contrastive = [b for b in branches if b != "none"]
    return {
        "method": config.method,
        "batches": len(branches),
        "optimizer_steps": steps,
        "trainable_parameters": int(sum(p.numel() for p in trainable)),
        "loss": log["loss"],
        "bc_loss": log["bc"],
        "thcl_loss": log["thcl"],
        "step_loss": log["step_loss"],
        "branches": branches,
        "triplet_batches": branches.count("triplet"),
        "infonce_batches": branches.count("infonce"),
        "contrastive_batches": len(contrastive),
        # Of the batches that had a contrastive term, the share that took the triplet branch.
        "triplet_fraction": (branches.count("triplet") / len(contrastive)) if contrastive else None,
        "final_loss": float(np.mean(log["loss"][-8:])),
        "wall_time_s": wall,
    }
