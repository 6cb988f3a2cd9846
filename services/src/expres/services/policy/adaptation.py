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

With `EncoderTraining` the encoder learns the site as well: every record that carries its frame is
embedded by a trainable copy of the base encoder (its frames augmented as in pre-training), the others
go in with their stored embeddings, and the adapter carries the adapted encoder beside the trunk's
LoRA. The stored embeddings (memory, retrieval, routing) stay in the frozen encoder's space.

Optimiser: AdamW, lr with linear warm-up then cosine decay, `grad_accumulation` retrieval-augmented
batches per optimiser step (the paper's batch 1 with accumulation 8; here they go through the trunk in
one forward, which gives the same gradient), gradient clipping ||grad||_inf <= 1, weight decay on the
LoRA parameters (the only trainable ones), bf16 autocast forward with fp32 parameters and gradients (on
CUDA; see `bf16_autocast`).

The dataclass defaults below are the paper's recipe for a 7B OpenVLA (`PAPER` preset: lr 2e-5, 2 epochs,
LoRA r 32 / alpha 16 on q/v). On a small trunk that budget moves nothing; a checkpoint carries its own
tuned values (`Checkpoint.adaptation_defaults`), which the trainer applies unless a job asks for the
paper preset. The training length is `steps` optimiser steps when set, else `epochs` passes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from expres.schemas.jobs import ADAPTATION_METHODS, ADAPTER_ENCODER_FILE, AdaptationMethod
from expres.services.policy.augment import AugmentConfig, augment
from expres.services.policy.checkpoint import encoder_id_of, round_to_storage_precision
from expres.services.policy.encoder import FusedVisionEncoder
from expres.services.policy.lora import ADAPTER_METADATA_FILE, check_adapter_directory
from expres.services.policy.protocol import AdaptablePolicy, FrameAdaptablePolicy
from expres.services.policy.records import TrainingBatch, TrainingRecord, check_record
from expres.services.policy.thcl import THCLConfig, thcl_loss
from expres.services.policy.trunk import bc_loss, distillation_loss

METHODS: tuple[str, ...] = ADAPTATION_METHODS


class AdaptationCancelled(RuntimeError):
    """`should_stop` asked to stop; no adapter was written."""


@dataclass(frozen=True)
class AdaptationConfig:
    method: AdaptationMethod = "full"
    epochs: int = 2
    steps: int | None = None  # optimiser steps; None: `epochs` passes over the batches
    learning_rate: float = 2e-5
    warmup_steps: int = 0  # linear warm-up before the cosine decay
    weight_decay: float = 1e-4
    grad_accumulation: int = 8
    grad_clip_inf: float = 1.0
    contrastive_weight: float = 0.3  # lambda
    margin: float = 0.5  # THCL alpha
    threshold: float = 1.0  # THCL beta
    temperature: float = 0.1  # THCL tau
    thcl_normalize: bool = False  # THCL on unit-length h (expres.services.policy.thcl); the paper: raw h
    # How L_BC weighs a batch's replayed successes. None (the paper's batch): one mean over every success
    # row, so with n_replay 5 the anchor and its retrieved successes, the site's data, carry 4/9 of the
    # cloning gradient and the job trains the site ~2x more weakly than naive fine-tuning does at the same
    # step count. A number w: L_BC = mean over anchor + retrieved successes + w * mean over the replayed
    # ones, i.e. replay becomes a rehearsal term beside the site's loss instead of diluting it.
    replay_weight: float | None = None
    # Weight of a distillation term on the replayed rows: KL(base || adapted) of their action-bin
    # distributions, with the base read from the same trunk with the adapter switched off. Hard labels
    # on replayed frames say only what the expert did; the base's full distribution says how the policy
    # behaved there, which is what closed-loop source success rests on (replay of logits, as in "dark
    # experience replay"). 0 = off (the paper: labels only). Only rows that replay earlier cycles get it.
    replay_distill: float = 0.0
    # How much an expert's step counts against a robot-made success in L_BC: a demonstration row weighs
    # `demo_weight` in its batch's mean, and a batch anchored on one counts `demo_weight` times in its
    # optimiser step. The robot's successes of a 30-50% policy are partly luck; cloning them as the
    # expert's equals pulls the policy away from the expert. 1 = the paper's (every success alike).
    demo_weight: float = 1.0
    # Regularisers of cloning for an adapter fitted to a dozen demonstrations (0 = off, the paper's):
    # closed loop shows the adapter frames and states near, never equal to, the ones it trained on.
    # `embedding_noise`: Gaussian noise of about this norm added to every training embedding, which is
    # then put back on the unit sphere, on the scale of the distance between an episode's neighbouring frames.
    # `state_noise`: Gaussian noise on the proprio states, in units of each dimension's standard
    # deviation over the job's records. `label_sigma`: L_BC against a Gaussian over the neighbouring
    # bins (sigma in bins) instead of the one bin, so that a bin next to the expert's costs less than
    # a far one (the bins are ordered; cross-entropy on one bin ignores that).
    embedding_noise: float = 0.0
    state_noise: float = 0.0
    label_sigma: float = 0.0
    # Weight in L_BC of the chunk's actions past the policy's `execute_steps` (the receding horizon
    # executes the first few and asks again, so the later ones are never run); 1 = every step alike.
    late_step_weight: float = 1.0
    lora_rank: int = 32
    lora_alpha: int = 16  # OpenVLA's fine-tuning recipe: alpha = min(rank, 16)
    lora_dropout: float = 0.0
    target_modules: tuple[str, ...] = ("q_proj", "v_proj")
    # None = auto: bf16 autocast on CUDA (the paper's mixed precision); fp32 on CPU, where bf16 matmuls
    # are emulated and an adaptation runs slower with it, not faster.
    bf16_autocast: bool | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {list(METHODS)}, got {self.method!r}")
        for name in ("epochs", "grad_accumulation", "lora_rank", "lora_alpha"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if self.steps is not None and (not isinstance(self.steps, int) or not 1 <= self.steps <= 1_000_000):
            raise ValueError(f"steps must be an integer in [1, 1000000] or null, got {self.steps!r}")
        if not isinstance(self.warmup_steps, int) or self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be an integer >= 0, got {self.warmup_steps!r}")
        for name in ("learning_rate", "grad_clip_inf"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("weight_decay", "contrastive_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.replay_weight is not None and not 0 <= self.replay_weight <= 100:
            raise ValueError(f"replay_weight must be in [0, 100] or null, got {self.replay_weight!r}")
        if not 0 <= self.replay_distill <= 100:
            raise ValueError(f"replay_distill must be in [0, 100], got {self.replay_distill!r}")
        if not 0 < self.demo_weight <= 100:
            raise ValueError(f"demo_weight must be in (0, 100], got {self.demo_weight!r}")
        if not 0 <= self.late_step_weight <= 1:
            raise ValueError(f"late_step_weight must be in [0, 1], got {self.late_step_weight!r}")
        for name, limit in (("embedding_noise", 2.0), ("state_noise", 10.0), ("label_sigma", 64.0)):
            if not 0 <= getattr(self, name) <= limit:
                raise ValueError(f"{name} must be in [0, {limit:g}], got {getattr(self, name)!r}")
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

    def optimizer_steps(self, n_batches: int) -> int:
        """How many optimiser steps training on `n_batches` retrieval-augmented batches takes."""
        if self.steps is not None:
            return self.steps
        return math.ceil(n_batches * self.epochs / self.grad_accumulation)


@dataclass(frozen=True)
class EncoderTraining:
    """Train the encoder with the trunk's LoRA, from the records' frames (whole-encoder fine-tuning).

    A frozen encoder keeps whatever its features lost under a site's shift; a dozen demonstrations
    cannot teach the trunk what is no longer in the embedding (docs/adaptation.md, "Adaptation on frames").
    """

    learning_rate: float = 1e-4  # peak, on the same warm-up and cosine schedule as the LoRA's
    # The pre-training augmentations on every training frame; None: the frames as stored.
    augmentation: AugmentConfig | None = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"encoder learning_rate must be a positive number, got {self.learning_rate}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class AdaptationResult:
    adapter_dir: Path
    metrics: dict[str, Any]  # losses per batch, per optimiser step, branch counts, wall time


ProgressCallback = Callable[[int, int], None]
StopCallback = Callable[[], bool]


def adapt(
    policy: AdaptablePolicy,
    batches: Sequence[TrainingBatch],
    config: AdaptationConfig | None = None,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
    output_dir: Path | None = None,
    init_adapter_dir: Path | None = None,
    encoder: EncoderTraining | None = None,
) -> AdaptationResult:
    """Train a LoRA adapter on `batches` (Algorithm 1) and save it in PEFT format: a fresh one, or one
    that starts from the adapter in `init_adapter_dir` (a warm start; it must have this config's LoRA
    rank, alpha and target modules). With `encoder`, the encoder learns too, from the records' frames
    (`policy` must be a `FrameAdaptablePolicy` and some success record must carry a frame).

    progress(done, total) is called after every optimiser step; should_stop() is polled before every
    step and a True answer raises AdaptationCancelled. The serving trunk of `policy` is never touched.
    """
    config = config or AdaptationConfig()
    if not batches:
        raise ValueError("adapt needs at least one training batch")
    _check_batches(policy, batches)
    started = time.perf_counter()
    torch.manual_seed(config.seed)
    model = _fresh_lora_trunk(policy, config)
    if init_adapter_dir is not None:
        _load_warm_start(policy, model, Path(init_adapter_dir), config, encoder is not None)
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=config.learning_rate, weight_decay=config.weight_decay)
    frames = None
    if encoder is not None:
        warm_encoder = (
            init_adapter_dir
            if init_adapter_dir is not None and adapts_encoder(Path(init_adapter_dir))
            else None
        )
        frames = FrameEncoder.for_job(policy, batches, encoder, config.seed, warm_encoder)
        encoder_parameters = list(frames.encoder.parameters())
        optimizer.add_param_group({"params": encoder_parameters, "peak_lr": encoder.learning_rate})
        trainable += encoder_parameters
    total_steps = config.optimizer_steps(len(batches))
    thcl_config = THCLConfig(config.margin, config.threshold, config.temperature, config.thcl_normalize)
    groups = _step_groups(len(batches), config, total_steps)
    noise = InputNoise.for_job(batches, config)
    log: dict[str, list[Any]] = {
        "loss": [],
        "bc": [],
        "thcl": [],
        "distill": [],
        "branch": [],
        "step_loss": [],
    }
    model.train()
    for step, group in enumerate(groups):
        if should_stop is not None and should_stop():
            raise AdaptationCancelled(f"adaptation stopped after {step} of {total_steps} optimiser steps")
        losses = _group_losses(
            policy, model, [batches[i] for i in group], config, thcl_config, log, noise, frames
        )
        loss = torch.stack(losses).sum() / config.grad_accumulation
        if loss.requires_grad:  # batches of failures alone (no BC row, no THCL) teach nothing
            loss.backward()
        _set_lr(optimizer, config, step, total_steps)
        torch.nn.utils.clip_grad_norm_(trainable, config.grad_clip_inf, norm_type=math.inf)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        log["step_loss"].append(float(np.mean(log["loss"][-len(group) :])))  # the group's, just logged
        if progress is not None:
            progress(step + 1, total_steps)
    model.eval()
    directory = (
        Path(output_dir) if output_dir is not None else Path(tempfile.mkdtemp(prefix="expres-adapter-"))
    )
    metrics = _metrics(log, total_steps, trainable, time.perf_counter() - started, config)
    save_adapter(model, directory, policy, config, metrics)
    if frames is not None:
        frames.save(directory)
    return AdaptationResult(directory, metrics)


def _step_groups(n_batches: int, config: AdaptationConfig, total_steps: int) -> list[list[int]]:
    """The batch indices of every optimiser step: passes over the batches in a fresh shuffled order
    each, cut into groups of `grad_accumulation` (a group may span two passes, as accumulation does)."""
    shuffler = random.Random(config.seed)
    stream: list[int] = []
    if config.steps is None:
        for _ in range(config.epochs):
            order = list(range(n_batches))
            shuffler.shuffle(order)
            stream += order
    else:
        while len(stream) < total_steps * config.grad_accumulation:
            order = list(range(n_batches))
            shuffler.shuffle(order)
            stream += order
    size = config.grad_accumulation
    return [stream[i : i + size] for i in range(0, len(stream), size)][:total_steps]


def score_bc(
    policy: AdaptablePolicy,
    records: Sequence[TrainingRecord],
    adapter_dir: Path | None = None,
    batch_size: int = 64,
) -> float:
    """Mean L_BC over the success records, for the base trunk or the base plus the adapter in adapter_dir.

    This is the trainer's gate (paper: F(T) <= epsilon): compare the score of a new adapter with the
    current one on held-out successes, earlier tasks and domains included. Lower is better.
    """
    return float(np.mean(score_bc_per_record(policy, records, adapter_dir, batch_size)))


def score_bc_per_record(
    policy: AdaptablePolicy,
    records: Sequence[TrainingRecord],
    adapter_dir: Path | None = None,
    batch_size: int = 64,
) -> np.ndarray:
    """L_BC of each success record (failures are skipped), in order: what `score_bc` averages."""
    successes = [r for r in records if r.success]
    if not successes:
        raise ValueError("score_bc needs at least one success record")
    for i, record in enumerate(successes):
        check_record(record, policy.embed_dim, policy.chunk_size, policy.action_dim, f"records[{i}]")
    trunk: torch.nn.Module = policy.fresh_base_trunk()
    frames = None
    if adapter_dir is not None:
        from peft import PeftModel

        check_adapter_directory(Path(adapter_dir), policy.checkpoint_id, policy.encoder_id)
        trunk = PeftModel.from_pretrained(trunk, str(adapter_dir))
        if adapts_encoder(Path(adapter_dir)):
            # As it serves: the records that carry their frame are embedded by the adapter's encoder.
            frames = FrameEncoder.of_adapter(policy, Path(adapter_dir))
    trunk.eval()
    losses = []
    with torch.inference_mode():
        for start in range(0, len(successes), batch_size):
            chunk = successes[start : start + batch_size]
            logits, _ = _forward_records(policy, trunk, chunk, frames=frames)
            losses.append(bc_loss(logits, _targets(policy, chunk), reduction="none").cpu().numpy())
    return np.concatenate(losses).astype(np.float64)


def save_adapter(
    model: Any, directory: Path, policy: AdaptablePolicy, config: AdaptationConfig, metrics: Mapping[str, Any]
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


def write_random_adapter(
    policy: AdaptablePolicy, directory: Path, seed: int, target_modules: Sequence[str], scale: float = 3.0
) -> Path:
    """A PEFT adapter for `policy` with random, large LoRA weights, so that it visibly changes the
    chunks (a trained one starts at B = 0, the base): what benchmarks serve when no training is timed."""
    from peft import LoraConfig, get_peft_model

    torch.manual_seed(seed)
    model = get_peft_model(
        policy.fresh_base_trunk(), LoraConfig(r=4, lora_alpha=4, target_modules=list(target_modules))
    )
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            if "lora_" in name:
                parameter.copy_(torch.randn_like(parameter) * scale)
    directory.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(directory))
    metadata = {"base_checkpoint_id": policy.checkpoint_id, "encoder_id": policy.encoder_id}
    (directory / ADAPTER_METADATA_FILE).write_text(json.dumps(metadata) + "\n")
    return directory


def _fresh_lora_trunk(policy: AdaptablePolicy, config: AdaptationConfig) -> Any:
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


def warm_start_mismatch(
    adapter_dir: Path, config: AdaptationConfig, trains_encoder: bool = False
) -> str | None:
    """Why the adapter in `adapter_dir` cannot be a warm start for `config` (None: it can). An adapter
    with its own encoder starts only a job that trains the encoder too (its trunk learned that
    encoder's features); a trunk adapter starts either kind (its features are the base encoder's, where
    a learning encoder starts)."""
    if adapts_encoder(adapter_dir) and not trains_encoder:
        return "it adapts the encoder and this job does not (set encoder_lr)"
    try:
        saved = json.loads((Path(adapter_dir) / "adapter_config.json").read_text())
    except (OSError, ValueError) as exc:
        return f"no readable adapter_config.json ({exc})"
    mine = {
        "r": config.lora_rank,
        "lora_alpha": config.lora_alpha,
        "target_modules": sorted(config.target_modules),
    }
    theirs = {
        "r": saved.get("r"),
        "lora_alpha": saved.get("lora_alpha"),
        "target_modules": sorted(saved.get("target_modules") or []),
    }
    differing = [name for name in mine if mine[name] != theirs[name]]
    return f"its LoRA {', '.join(differing)} differ from this job's" if differing else None


def _load_warm_start(
    policy: AdaptablePolicy, model: Any, adapter_dir: Path, config: AdaptationConfig, trains_encoder: bool
) -> None:
    from peft import set_peft_model_state_dict
    from safetensors.torch import load_file

    check_adapter_directory(adapter_dir, policy.checkpoint_id, policy.encoder_id)
    reason = warm_start_mismatch(adapter_dir, config, trains_encoder)
    if reason is not None:
        raise ValueError(f"cannot warm-start from {adapter_dir.name}: {reason}")
    weights = load_file(str(adapter_dir / "adapter_model.safetensors"), device=str(policy.device))
    outcome = set_peft_model_state_dict(model, weights)
    unexpected = [k for k in getattr(outcome, "unexpected_keys", []) if "lora_" in k]
    if unexpected:
        raise ValueError(f"cannot warm-start from {adapter_dir.name}: unexpected weights {unexpected[:3]}")


def _group_losses(
    policy: AdaptablePolicy,
    model: Any,
    group: Sequence[TrainingBatch],
    config: AdaptationConfig,
    thcl_config: THCLConfig,
    log: dict[str, list[Any]],
    noise: InputNoise | None = None,
    frames: FrameEncoder | None = None,
) -> list[torch.Tensor]:
    """One loss per batch of the group (L_BC over its successes + lambda * L_THCL), from one forward
    (of inputs perturbed by `noise`, when given; the frames through the learning encoder, with `frames`)."""
    retrieved = config.uses_retrieved_records
    layouts = []  # per batch: (first row, successes, failures, replayed) as used
    records: list[TrainingRecord] = []
    for batch in group:
        successes = list(batch.successes) if retrieved else []
        failures = list(batch.failures) if retrieved else []
        replayed = list(batch.replayed) if retrieved else []
        layouts.append((len(records), len(successes), len(failures), len(replayed)))
        records += [batch.anchor, *successes, *failures, *replayed]
    ends = [start for start, *_ in layouts[1:]] + [len(records)]
    device_type = policy.device.type
    bf16 = config.bf16_autocast if config.bf16_autocast is not None else device_type == "cuda"
    with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):
        logits, h = _forward_records(policy, model, records, noise, frames)
    h = h.float()
    success_rows = [i for i, r in enumerate(records) if r.success]  # failures never enter cloning
    per_row = torch.zeros(len(records), device=h.device)
    if success_rows:
        per_row[success_rows] = bc_loss(
            logits[success_rows],
            _targets(policy, [records[i] for i in success_rows]),
            reduction="none",
            label_sigma=config.label_sigma,
            step_weights=_step_weights(policy, config),
        )
    row_weight = torch.tensor(
        [config.demo_weight if r.demonstration else 1.0 for r in records], device=h.device
    )
    per_row_kl = _replay_distillation(policy, model, records, layouts, ends, logits, config)
    weight = config.effective_contrastive_weight
    losses = []
    for batch, (start, n_pos, n_neg, n_replay), end in zip(group, layouts, ends, strict=True):
        if config.replay_weight is None or not n_replay:
            bc = _weighted_mean(per_row, row_weight, [i for i in range(start, end) if records[i].success])
        else:
            replay_start = end - n_replay
            site_rows = [i for i in range(start, replay_start) if records[i].success]
            site = _weighted_mean(per_row, row_weight, site_rows)
            replay = _mean_of(per_row, list(range(replay_start, end)))  # replayed rows are successes
            bc = site + config.replay_weight * replay
        loss = bc
        if per_row_kl is not None and n_replay:
            distill = _mean_of(per_row_kl, list(range(end - n_replay, end)))
            loss = loss + config.replay_distill * distill
            log["distill"].append(float(distill.item()))
        branch = "none"
        if weight > 0 and batch.anchor.success and n_pos and n_neg:
            negatives = h[start + 1 + n_pos : start + 1 + n_pos + n_neg]
            out = thcl_loss(h[start], h[start + 1], negatives, thcl_config)
            loss = loss + weight * out.loss
            branch = out.branch
            log["thcl"].append(float(out.loss.item()))
        log["loss"].append(float(loss.item()))
        log["bc"].append(float(bc.item()))
        log["branch"].append(branch)
        losses.append(loss)
    if config.demo_weight != 1.0:
        # A batch counts by its anchor's kind; rescaled so that the step's mean weight stays 1 and the
        # learning rate means the same whatever the mix.
        anchor_weight = [config.demo_weight if b.anchor.demonstration else 1.0 for b in group]
        scale = len(group) / sum(anchor_weight)
        losses = [loss * (w * scale) for loss, w in zip(losses, anchor_weight, strict=True)]
    return losses


def _replay_distillation(
    policy: AdaptablePolicy,
    model: Any,
    records: Sequence[TrainingRecord],
    layouts: Sequence[tuple[int, int, int, int]],
    ends: Sequence[int],
    logits: torch.Tensor,
    config: AdaptationConfig,
) -> torch.Tensor | None:
    """KL(base || adapted) per row (zero outside each batch's replayed rows, its last n_replay), or None
    when the term is off."""
    if config.replay_distill <= 0:
        return None
    replay_rows = [i for (_, _, _, n), end in zip(layouts, ends, strict=True) for i in range(end - n, end)]
    if not replay_rows:
        return None
    with torch.no_grad(), model.disable_adapter():  # the base trunk: the same weights, LoRA bypassed
        teacher, _ = _forward_records(policy, model, [records[i] for i in replay_rows])
    per_row = torch.zeros(len(records), device=logits.device)
    per_row[replay_rows] = distillation_loss(logits[replay_rows], teacher, reduction="none")
    return per_row


def _mean_of(values: torch.Tensor, rows: list[int]) -> torch.Tensor:
    return values[rows].mean() if rows else torch.zeros((), device=values.device)


def _weighted_mean(values: torch.Tensor, weights: torch.Tensor, rows: list[int]) -> torch.Tensor:
    if not rows:
        return torch.zeros((), device=values.device)
    return (values[rows] * weights[rows]).sum() / weights[rows].sum()


def _step_weights(policy: AdaptablePolicy, config: AdaptationConfig) -> torch.Tensor | None:
    """L_BC's weight per chunk position: 1 for the executed ones, `late_step_weight` after (None: all 1)."""
    if config.late_step_weight == 1.0:
        return None
    weights = torch.ones(policy.chunk_size, device=policy.device)
    weights[max(1, policy.execute_steps) :] = config.late_step_weight
    return weights


@dataclass
class InputNoise:
    """The training inputs' perturbation (`embedding_noise`, `state_noise`), drawn from the job's seed."""

    rng: np.random.Generator
    embedding_norm: float
    state_scale: np.ndarray | None  # per-dimension standard deviation of the noise; None: states untouched

    @classmethod
    def for_job(cls, batches: Sequence[TrainingBatch], config: AdaptationConfig) -> InputNoise | None:
        if config.embedding_noise <= 0 and config.state_noise <= 0:
            return None
        scale = None
        if config.state_noise > 0:
            states = [
                r.state
                for b in batches
                for r in (b.anchor, *b.successes, *b.failures, *b.replayed)
                if r.state is not None
            ]
            if len(states) >= 2:
                scale = config.state_noise * np.std(np.stack(states), axis=0).astype(np.float32)
        return cls(np.random.default_rng([config.seed, 0x6E6F6973]), config.embedding_noise, scale)

    def embeddings(self, embeddings: np.ndarray) -> np.ndarray:
        if self.embedding_norm <= 0:
            return embeddings
        dim = embeddings.shape[-1]
        # Per-dimension sigma / sqrt(D): the noise vector's norm is about `embedding_norm` in any D.
        noisy = embeddings + self.rng.normal(0.0, self.embedding_norm / math.sqrt(dim), embeddings.shape)
        return (noisy / np.linalg.norm(noisy, axis=-1, keepdims=True)).astype(np.float32)

    def states(self, states: np.ndarray) -> np.ndarray:
        if self.state_scale is None:
            return states
        return (states + self.rng.normal(0.0, 1.0, states.shape) * self.state_scale).astype(np.float32)


def _forward_records(
    policy: AdaptablePolicy,
    trunk: Any,
    records: Sequence[TrainingRecord],
    noise: InputNoise | None = None,
    frames: FrameEncoder | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    embeddings = np.stack([r.embedding for r in records])
    present = np.array([r.state is not None for r in records])
    states = None
    if policy.state_dim and present.any():
        states = np.stack(
            [r.state if r.state is not None else np.zeros(policy.state_dim, np.float32) for r in records]
        )
    if noise is not None:
        embeddings = noise.embeddings(embeddings)
        states = None if states is None else noise.states(states)
    instructions = [r.instruction for r in records]
    if frames is not None:
        return frames.policy.trunk_forward(
            trunk, frames.embeddings(records, embeddings), instructions, states, present
        )
    return policy.trunk_forward(trunk, embeddings, instructions, states, present)


class FrameEncoder:
    """The learning encoder of an `EncoderTraining` job: embeds the records that carry a frame."""

    def __init__(
        self,
        policy: FrameAdaptablePolicy,
        training: EncoderTraining,
        seed: int,
        start_from: Path | None = None,
    ) -> None:
        """`start_from`: an adapter directory whose encoder this one starts from (a warm start)."""
        self.policy = policy
        self.training = training
        self.encoder = policy.fresh_base_encoder()
        if start_from is not None:
            self.encoder.load_state_dict(_adapter_encoder_state(Path(start_from)))
        self.encoder.train().requires_grad_(True)
        self.generator = torch.Generator().manual_seed(seed)

    @classmethod
    def for_job(
        cls,
        policy: AdaptablePolicy,
        batches: Sequence[TrainingBatch],
        training: EncoderTraining,
        seed: int,
        start_from: Path | None = None,
    ) -> FrameEncoder:
        if not isinstance(policy, FrameAdaptablePolicy):
            raise ValueError(f"{type(policy).__name__} cannot train its encoder (not a FrameAdaptablePolicy)")
        if not any(r.frame is not None and r.success for b in batches for r in b.records):
            raise ValueError("encoder training needs frames: no success record of the batches carries one")
        return cls(policy, training, seed, start_from)

    @classmethod
    def of_adapter(cls, policy: AdaptablePolicy, adapter_dir: Path) -> FrameEncoder:
        """The encoder an adapter carries, frozen, embedding frames as it serves them (no augmentation):
        what scoring that adapter on records with frames runs."""
        if not isinstance(policy, FrameAdaptablePolicy):
            raise ValueError(
                f"adapter {Path(adapter_dir).name} adapts the encoder, which {type(policy).__name__} cannot run"
            )
        frames = cls(policy, EncoderTraining(augmentation=None), 0, adapter_dir)
        frames.encoder.eval().requires_grad_(False)
        return frames

    def embeddings(self, records: Sequence[TrainingRecord], stored: np.ndarray) -> torch.Tensor:
        """(B, embed_dim): the learning encoder's embedding of each record with a frame, the stored (or
        noised) embedding of the others; differentiable in the encoder's weights."""
        device = self.policy.device
        out = torch.from_numpy(stored).to(device)
        rows = [i for i, r in enumerate(records) if r.frame is not None]
        if not rows:
            return out
        # Frames of one size go through the encoder's resize together; `frame_pixels` brings every
        # size to the encoder's input, so the groups join in one encoder pass.
        by_shape: dict[tuple[int, ...], list[int]] = {}
        for i in rows:
            by_shape.setdefault(records[i].frame.shape, []).append(i)  # type: ignore[union-attr]
        order = [i for group in by_shape.values() for i in group]
        pixels = torch.cat(
            [
                self.policy.frame_pixels(np.stack([records[i].frame for i in group]))  # type: ignore[misc]
                for group in by_shape.values()
            ]
        )
        if self.training.augmentation is not None:
            pixels = augment(pixels, self.training.augmentation, self.generator)
        encoded = self.encoder(pixels.to(device))
        return out.index_put((torch.tensor(order, device=device),), encoded.to(out.dtype))

    def save(self, directory: Path) -> None:
        """The adapted encoder in fp16 beside the LoRA, and what it is in the adapter's metadata."""
        from safetensors.torch import save_file

        self.encoder.eval()
        round_to_storage_precision(self.encoder)  # so the id names the weights a load gives back
        tensors = {
            name: t.detach().to(torch.float16).contiguous().cpu()
            for name, t in self.encoder.state_dict().items()
        }
        save_file(tensors, str(directory / ADAPTER_ENCODER_FILE))
        metadata_path = directory / ADAPTER_METADATA_FILE
        metadata = json.loads(metadata_path.read_text())
        metadata["encoder"] = {
            "file": ADAPTER_ENCODER_FILE,
            "adapted_encoder_id": (
                encoder_id_of(self.encoder) if isinstance(self.encoder, FusedVisionEncoder) else None
            ),
            "training": self.training.to_dict(),
        }
        metadata_path.write_text(json.dumps(metadata, indent=2) + "\n")


def adapts_encoder(adapter_dir: Path) -> bool:
    """Whether the adapter in `adapter_dir` carries its own encoder."""
    return (Path(adapter_dir) / ADAPTER_ENCODER_FILE).is_file()


def _adapter_encoder_state(adapter_dir: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return {k: v.float() for k, v in load_file(str(adapter_dir / ADAPTER_ENCODER_FILE)).items()}


def _targets(policy: AdaptablePolicy, records: Sequence[TrainingRecord]) -> torch.Tensor:
    chunks = np.stack([r.action_chunk for r in records])
    bins = policy.target_bins(chunks)
    return torch.from_numpy(bins).to(policy.device)


def _check_batches(policy: AdaptablePolicy, batches: Sequence[TrainingBatch]) -> None:
    for b, batch in enumerate(batches):
        if not isinstance(batch, TrainingBatch):
            raise ValueError(f"batches[{b}] must be a TrainingBatch, got {type(batch).__name__}")
        groups = (
            ("anchor", [batch.anchor]),
            ("successes", batch.successes),
            ("failures", batch.failures),
            ("replayed", batch.replayed),
        )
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
        if any(not r.success for r in batch.replayed):
            raise ValueError(f"batches[{b}].replayed holds a record with success=False")


def _set_lr(optimizer: torch.optim.Optimizer, config: AdaptationConfig, step: int, total: int) -> None:
    """Warm-up then cosine decay of each parameter group's peak (`peak_lr`, else the config's)."""
    warmup = min(config.warmup_steps, max(total - 1, 0))
    if step < warmup:
        scale = (step + 1) / (warmup + 1)
    else:
        progress = (step - warmup) / max(total - warmup, 1)
        scale = 0.5 * (1.0 + math.cos(math.pi * progress))
    for group in optimizer.param_groups:
        group["lr"] = group.get("peak_lr", config.learning_rate) * scale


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
        "distill_loss": log["distill"],
        "step_loss": log["step_loss"],
        "branches": branches,
        "triplet_batches": branches.count("triplet"),
        "infonce_batches": branches.count("infonce"),
        "contrastive_batches": len(contrastive),
        # Of the batches that had a contrastive term, the share that took the triplet branch.
        "triplet_fraction": (branches.count("triplet") / len(contrastive)) if contrastive else None,
        "final_loss": float(np.mean(log["loss"][-8:])),
        # How far the adapter has drifted from the base on replayed rows at the end (None: no term).
        "final_distill_loss": float(np.mean(log["distill"][-8:])) if log["distill"] else None,
        "wall_time_s": wall,
    }
