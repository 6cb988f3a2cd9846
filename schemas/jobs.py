"""Contracts of the job queue and the adapter registry (both held by the memory service).

Jobs: the inference service creates adaptation jobs; trainer workers claim them with a lease, renew it
with heartbeats that report progress, and complete or fail them. A lease that runs out (worker killed)
puts the job back in the queue; a cancelled job's next heartbeat answers `stop: true`.

Adapters: PEFT-format LoRA adapters (`adapter_config.json` + `adapter_model.safetensors`) with the
metadata needed to know what they are; one adapter at most is active, and that choice is persisted.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal, get_args

from pydantic import BaseModel, Field

from expres.schemas.common import StrictModel

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
FINISHED_JOB_STATES: frozenset[str] = frozenset({"succeeded", "failed", "cancelled"})
# Paper ablations: full ExpReS, -C (no THCL), -R (uniform instead of retrieval), -E (no replay), plain LoRA.
AdaptationMethod = Literal["full", "no_contrastive", "no_retrieval", "no_replay", "naive"]
ADAPTATION_METHODS: tuple[AdaptationMethod, ...] = get_args(AdaptationMethod)  # the one list of methods
# Where a job's hyper-parameters start: `default`, the values the base checkpoint carries (tuned for it);
# `paper`, the paper's recipe for a 7B OpenVLA (lr 2e-5, 2 epochs, LoRA r 32 on q/v), whatever the model.
AdaptationPreset = Literal["default", "paper"]

REQUIRED_ADAPTER_FILES = ("adapter_config.json", "adapter_model.safetensors")
# Everything an adapter may hold: PEFT's two files, the project's metadata and PEFT's model card. Nothing
# else (no pickled `.bin`/`.pt` weights a loader could execute).
ALLOWED_ADAPTER_FILES = (*REQUIRED_ADAPTER_FILES, "expres_adapter.json", "README.md")
ADAPTER_FILE_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"


class AdaptationSpec(StrictModel):
    """What an adaptation job should do; the trainer interprets it."""

    method: AdaptationMethod = "full"
    preset: AdaptationPreset = Field(
        default="default",
        description="`default`: the hyper-parameters the base checkpoint carries, tuned for it; `paper`: "
        "the paper's 7B recipe. Overrides apply on top.",
    )
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description='Hyper-parameter overrides, e.g. {"learning_rate": 1e-4, "steps": 300}.',
    )
    episode_ids: list[str] | None = Field(
        default=None,
        max_length=100_000,
        description="Train on these episodes; null: the data of the current cycle.",
    )
    base_checkpoint_id: str | None = Field(default=None, max_length=200, description="Checkpoint to adapt.")
    activate: bool = Field(default=True, description="Activate the resulting adapter if it passes the gate.")


class JobCreate(StrictModel):
    spec: AdaptationSpec = Field(default_factory=AdaptationSpec)
    exclusive: bool = Field(
        default=False,
        description="Refuse (409) if another job is queued or running: never two adaptations at once.",
    )
    max_attempts: int | None = Field(
        default=None,
        ge=1,
        le=100,
        description="Lease expiries tolerated before the job fails; default from settings.",
    )


class JobProgress(BaseModel):
    step: int = Field(default=0, ge=0)
    total: int = Field(default=0, ge=0, description="0 while unknown.")
    message: str | None = Field(default=None, max_length=1000)


class Job(BaseModel):
    id: str
    state: JobState
    spec: AdaptationSpec
    progress: JobProgress
    metrics: dict[str, Any] = Field(description="Latest metrics reported (losses, triplet fraction, ...).")
    result: dict[str, Any] | None = Field(default=None, description="What the worker reported on completion.")
    error: str | None = None
    worker_id: str | None = Field(default=None, description="Holder of the lease while running.")
    lease_expires_at: datetime | None = None
    attempts: int = Field(description="Times the job was claimed.")
    max_attempts: int
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    updated_at: datetime


class ClaimRequest(StrictModel):
    worker_id: str = Field(min_length=1, max_length=200)
    lease_s: float = Field(
        default=60.0, gt=0, le=3600, description="The lease lasts this long unless renewed."
    )


class ClaimResponse(BaseModel):
    job: Job | None = Field(description="The claimed job (now running), or null when the queue is empty.")


class HeartbeatRequest(StrictModel):
    worker_id: str = Field(min_length=1, max_length=200)
    progress: JobProgress | None = None
    metrics: dict[str, Any] | None = Field(default=None, description="Merged into the job's metrics.")
    lease_s: float | None = Field(
        default=None, gt=0, le=3600, description="New lease length; default: the claim's."
    )


class HeartbeatResponse(BaseModel):
    state: JobState
    stop: bool = Field(description="True when the worker must stop (the job was cancelled).")
    lease_expires_at: datetime | None


class CompleteRequest(StrictModel):
    worker_id: str = Field(min_length=1, max_length=200)
    result: dict[str, Any] = Field(default_factory=dict, description="E.g. adapter id, gate outcome.")
    metrics: dict[str, Any] = Field(default_factory=dict)


class FailRequest(StrictModel):
    worker_id: str = Field(min_length=1, max_length=200)
    error: str = Field(min_length=1, max_length=10_000)
    retry: bool = Field(default=False, description="Put the job back in the queue if attempts remain.")
    metrics: dict[str, Any] = Field(default_factory=dict)


class AdapterMetadata(StrictModel):
    job_id: str | None = Field(default=None, max_length=200, description="The job that trained it.")
    base_checkpoint_id: str = Field(min_length=1, max_length=200, description="Checkpoint it adapts.")
    encoder_id: str = Field(min_length=1, max_length=200, description="Encoder of the embeddings it used.")
    method: AdaptationMethod | None = None
    metrics: dict[str, Any] = Field(default_factory=dict, description="Training and gate metrics.")
    description: str | None = Field(default=None, max_length=2000)


class AdapterUpload(StrictModel):
    """JSON upload: metadata plus files as base64 (multipart/form-data is the other way)."""

    metadata: AdapterMetadata
    files: dict[str, str] = Field(
        description="File name -> base64 content; must include adapter_config.json and "
        "adapter_model.safetensors."
    )


class AdapterFile(BaseModel):
    name: str
    size_bytes: int
    sha256: str


class Adapter(AdapterMetadata):
    id: str
    created_at: datetime
    files: list[AdapterFile]
    active: bool


class ActiveAdapter(BaseModel):
    adapter: Adapter | None = Field(description="The active adapter, or null: the base model serves.")
    activated_at: datetime | None = None
