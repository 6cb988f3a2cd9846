"""Contracts of the job queue and the adapter registry (both held by the memory service).

Jobs: the inference service creates adaptation jobs; trainer workers claim them with a lease, renew it
with heartbeats that report progress, and complete or fail them. A lease that runs out (worker killed)
puts the job back in the queue; a cancelled job's next heartbeat answers `stop: true`.

Adapters: PEFT-format LoRA adapters (`adapter_config.json` + `adapter_model.safetensors`) with the
metadata needed to know what they are. Every adapter belongs to one site (the `domain` label of the
experiences it was trained on); each site has at most one active adapter (none: the base serves there),
and at most one canary, a candidate that serves a share of the site's episodes until their outcomes
decide between it and the incumbent. The per-site map is persisted.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal, get_args

from pydantic import BaseModel, Field

from expres.schemas.common import StrictModel
from expres.schemas.defaults import DEFAULT_SITE

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
FINISHED_JOB_STATES: frozenset[str] = frozenset({"succeeded", "failed", "cancelled"})
# Paper ablations: full ExpReS, -C (no THCL), -R (uniform instead of retrieval), -E (no replay), plain LoRA.
AdaptationMethod = Literal["full", "no_contrastive", "no_retrieval", "no_replay", "naive"]
ADAPTATION_METHODS: tuple[AdaptationMethod, ...] = get_args(AdaptationMethod)  # the one list of methods
# Where a job's hyper-parameters start: `default`, the values the base checkpoint carries (tuned for it);
# `paper`, the paper's recipe for a 7B OpenVLA (lr 2e-5, 2 epochs, LoRA r 32 on q/v), whatever the model.
AdaptationPreset = Literal["default", "paper"]

REQUIRED_ADAPTER_FILES = ("adapter_config.json", "adapter_model.safetensors")
# Everything an adapter may hold: PEFT's two files, the project's metadata, PEFT's model card and the
# adapted frame encoder of an adapter that trained it (`encoder.safetensors`, named in its metadata).
# Nothing else (no pickled `.bin`/`.pt` weights a loader could execute).
ADAPTER_ENCODER_FILE = "encoder.safetensors"
ALLOWED_ADAPTER_FILES = (*REQUIRED_ADAPTER_FILES, "expres_adapter.json", "README.md", ADAPTER_ENCODER_FILE)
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
    site: str | None = Field(
        default=None,
        min_length=1,
        max_length=200,
        description="The site this job adapts for; null: the site of its anchors (the memory refuses a "
        "job whose anchors span several sites without one).",
    )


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
    site: str = Field(
        default=DEFAULT_SITE,
        min_length=1,
        max_length=200,
        description="The site it was trained for; it serves only there.",
    )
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
    active: bool = Field(description="The active adapter of its site.")
    canary: bool = Field(default=False, description="The candidate of its site's running canary.")


class ActiveAdapter(BaseModel):
    adapter: Adapter | None = Field(description="The active adapter, or null: the base model serves.")
    activated_at: datetime | None = None
    site: str = Field(default=DEFAULT_SITE, description="The site this answer is about.")


CanaryDecision = Literal["running", "promoted", "rolled_back", "kept_incumbent", "stopped"]


class CanaryRule(StrictModel):
    """When a canary decides (the defaults and their operating characteristics: docs/adaptation.md)."""

    share: float = Field(
        default=0.5, gt=0, lt=1, description="Share of the site's new episodes the candidate serves."
    )
    min_episodes: int = Field(
        default=20, ge=1, le=10_000, description="Outcomes each arm needs before the rule may decide."
    )
    max_episodes: int = Field(
        default=60,
        ge=1,
        le=100_000,
        description="Outcomes per arm after which, undecided, the incumbent stays.",
    )
    promote_at: float = Field(
        default=0.95, gt=0.5, lt=1, description="Promote when P(candidate >= incumbent) reaches this."
    )
    rollback_at: float = Field(
        default=0.1, gt=0, lt=0.5, description="Roll back when P(candidate >= incumbent) falls to this."
    )
    at_cap: Literal["incumbent", "leader"] = Field(
        default="incumbent",
        description="Undecided when both arms reach `max_episodes`: the incumbent stays (`incumbent`), or "
        "the arm ahead serves, the candidate when P(candidate >= incumbent) > 0.5 (`leader`).",
    )


class ArmCounts(BaseModel):
    adapter_id: str | None = Field(description="The adapter of this arm; null: the base model.")
    episodes: int = 0
    successes: int = 0


class Canary(BaseModel):
    candidate: ArmCounts
    incumbent: ArmCounts
    rule: CanaryRule
    started_at: datetime
    p_candidate_better: float = Field(
        description="P(candidate's success rate >= incumbent's) under Beta(1, 1) priors and the counts."
    )
    decision: CanaryDecision = "running"
    decided_at: datetime | None = None


class CanaryStart(StrictModel):
    rule: CanaryRule = Field(default_factory=CanaryRule)


class CanaryOutcome(StrictModel):
    """An outcome the inference service counts for a site's canary: which adapter served the episode."""

    site: str = Field(min_length=1, max_length=200)
    episode_id: str = Field(min_length=1, max_length=200)
    adapter_id: str | None = Field(description="The adapter that served it; null: the base model.")
    success: bool


class DeactivateRequest(StrictModel):
    site: str | None = Field(
        default=None, min_length=1, max_length=200, description="The site back to the base; null: every site."
    )


class SiteAdapters(BaseModel):
    """What serves at one site: its active adapter (null: the base) and its canary, if one runs."""

    site: str
    adapter: Adapter | None
    activated_at: datetime | None = None
    canary: Canary | None = None
    last_canary: Canary | None = Field(default=None, description="The last decided canary of this site.")


class SiteMap(BaseModel):
    sites: list[SiteAdapters] = Field(description="Every site with an active adapter or a canary, by name.")
