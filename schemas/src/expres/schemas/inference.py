"""Contracts of the inference service: actions, episode outcomes, demonstrations, adaptations, adapters.

A robot asks `POST /v1/act` for an action chunk (H x 7) at each query step of an episode, executes some
of its actions, and at the end reports `POST /v1/episodes/{episode_id}/outcome` with the actions it
actually executed. The service kept the frame embeddings of that episode, so the outcome carries no
pixels: the experiences (paper 4.1) are built server-side and written to the memory service. Expert
demonstrations arrive whole through `POST /v1/demonstrations`. Adaptations (Algorithm 1) are jobs run
by trainer workers; their LoRA adapters are hot-swapped into the serving policy.

The OpenVLA `deploy.py` contract (`POST /act`, json_numpy bodies) is described by `OpenVLAActRequest`
for documentation only: that route parses its body itself.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, StrictBool, field_validator, model_validator

from expres.schemas.common import StrictModel
from expres.schemas.jobs import AdaptationMethod, AdaptationPreset, Canary, JobState
from expres.schemas.memory import ACTION_COLUMNS, ACTION_DIM

ImageFormat = Literal["auto", "png", "jpeg", "raw"]
BufferName = Literal["success", "failure"]
# Episode ids travel in URL paths: keep them to characters that need no escaping.
EPISODE_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._:-]{0,199}$"
MAX_DEMO_FRAMES = 2000  # frames one demonstration request may carry


def _check_action_rows(rows: list[list[float]], what: str) -> list[list[float]]:
    for row_index, row in enumerate(rows):
        if len(row) != ACTION_DIM:
            raise ValueError(
                f"{what} row {row_index} has {len(row)} values; expected {ACTION_DIM} ({ACTION_COLUMNS})"
            )
        for column, value in enumerate(row):
            if not math.isfinite(value):
                raise ValueError(
                    f"{what} row {row_index} value {column} is {value}; expected a finite number"
                )
    return rows


def _check_finite(values: list[float] | None, what: str) -> list[float] | None:
    if values is not None:
        for index, value in enumerate(values):
            if not math.isfinite(value):
                raise ValueError(f"{what} [{index}] is {value}; expected a finite number")
    return values


class ImageSpec(StrictModel):
    """How a frame's bytes are read: a PNG or JPEG file, or raw uint8 pixels with their shape."""

    format: ImageFormat = Field(
        "auto",
        description="`png` or `jpeg` (a file), `raw` (H*W*3 uint8 bytes, row-major RGB, needs `shape`), "
        "or `auto`: PNG/JPEG recognised by their signature.",
    )
    shape: list[int] | None = Field(
        None, min_length=3, max_length=3, description="[H, W, 3] of a `raw` image; ignored otherwise."
    )

    @model_validator(mode="after")
    def _raw_needs_shape(self) -> ImageSpec:
        if self.format == "raw":
            if self.shape is None:
                raise ValueError("shape: a raw image needs its shape [H, W, 3]")
            height, width, channels = self.shape
            if height < 1 or width < 1 or channels != 3:
                raise ValueError(f"shape: expected [H >= 1, W >= 1, 3], got {self.shape}")
        return self


class ImageIn(ImageSpec):
    """An RGB frame: base64 of a PNG or JPEG file, or base64 of raw uint8 pixels with their shape.

    Any size is accepted within the pixel limit and resized to the service's input size; frames whose
    declared or decoded size exceeds the limit (decompression bombs) are refused with 422.
    """

    data: str = Field(min_length=1, description="Base64 (standard alphabet, padding optional) of the bytes.")


# A bare string is a base64 PNG/JPEG file (`format: auto`), the common case for simple clients; an empty
# one is refused here, naming the field (decoding it later raised a validation error of its own: a 500).
ImageField = Annotated[str, Field(min_length=1)] | ImageIn


class ActQuery(StrictModel):
    """What a query of the policy says besides its frame (the frame travels as `ActRequest.image` in a
    JSON body, or as bytes after an `ActStreamHeader`)."""

    instruction: str = Field(min_length=1, max_length=4096, description="The natural-language command.")
    state: list[float] | None = Field(
        None,
        max_length=256,
        description="Proprioceptive state (end-effector pose, gripper) in the checkpoint's state layout; "
        "omit when the robot has none or the policy takes none.",
    )
    episode_id: str | None = Field(
        None,
        pattern=EPISODE_ID_PATTERN,
        description="The episode this query belongs to: its frame embedding is kept for the outcome report "
        "(unless `record` is false), and the episode keeps the adapter chosen at its first query. Omit for "
        "a one-off query (routed on its own frame).",
    )
    step_index: int | None = Field(
        None,
        ge=0,
        le=1_000_000,
        description="Index, in the episode's executed-action sequence, of the first action this query's "
        "chunk will produce (0 for the first query). Required with `episode_id` unless `record` is false.",
    )
    record: StrictBool = Field(
        True,
        description="false: keep nothing of this query for an outcome (an evaluation); the episode is "
        "still routed once and keeps its adapter.",
    )
    site: str | None = Field(
        None,
        min_length=1,
        max_length=200,
        description="The site this robot is at: that site's adapter serves (its base if it has none). "
        "Omit to let the memory route the episode (its first frame's nearest experiences vote).",
    )
    steer: StrictBool | None = Field(
        None,
        description="Steer this chunk with the site's nearest stored successes of the same command "
        "(true), or not (false); null: as the service's `EXPRES_STEERING` says for the site.",
    )

    @field_validator("state")
    @classmethod
    def _state_finite(cls, state: list[float] | None) -> list[float] | None:
        return _check_finite(state, "state value")

    @model_validator(mode="after")
    def _step_with_episode(self) -> ActQuery:
        if self.episode_id is not None and self.step_index is None and self.record:
            raise ValueError("step_index: required when episode_id is given (or record: false)")
        return self


class ActRequest(ActQuery):
    """One query of the policy: the current camera frame and the command."""

    image: ImageField = Field(description="The camera frame: a base64 PNG/JPEG string or an `ImageIn`.")


class ActStreamHeader(ActQuery):
    """The header of a binary `/v1/act/stream` message: the query, and how the frame bytes after it
    are read (`expres.schemas.act_stream`)."""

    image: ImageSpec = Field(
        default_factory=ImageSpec, description="The format of the frame bytes after the header."
    )


RouteKind = Literal["explicit", "routed", "fallback"]
CanaryArm = Literal["incumbent", "candidate"]


class RouteInfo(BaseModel):
    """Which adapter served, for which site, and how that was chosen (once per episode)."""

    site: str | None = Field(description="The site served; null: none (the base, by fallback).")
    how: RouteKind = Field(
        description="`explicit`: the request named the site; `routed`: the memory's nearest experiences "
        "voted for it; `fallback`: the base serves (nothing similar enough in memory, or memory down)."
    )
    margin: float | None = Field(
        None, description="Routed: the winning site's share of the vote minus the runner-up's, in [0, 1]."
    )
    similarity: float | None = Field(None, description="Routed: the best neighbour's cosine similarity.")
    canary_arm: CanaryArm | None = Field(
        None, description="The arm of the site's running canary this episode was assigned to."
    )


class StageTimings(BaseModel):
    """Where the time of one `/v1/act` went, in milliseconds, measured in the server."""

    decode_ms: float = Field(description="Base64 and image decoding, validation and resizing.")
    queue_ms: float = Field(description="Waiting in the dynamic batcher for a batch to form and start.")
    infer_ms: float = Field(description="The batch's forward pass (encoder + trunk), shared by its requests.")
    route_ms: float = Field(
        0.0, description="Choosing the adapter: the first frame's embedding and the memory's vote (routed)."
    )
    steer_ms: float = Field(
        0.0,
        description="Steering: the frame's embedding and the memory's nearest successes (0: not steered).",
    )
    total_ms: float = Field(description="From request parsed to response built.")


class SteeringNeighbour(BaseModel):
    id: int = Field(description="The stored experience.")
    similarity: float = Field(description="Its frame's cosine similarity to this query's frame.")
    episode_id: str


class SteeringInfo(BaseModel):
    """How the chunk was steered by stored successes (`docs/adaptation.md`, steering)."""

    weight: float = Field(
        description="The prior's weight in log p + weight * log prior (0: no neighbour was close enough)."
    )
    neighbours: list[SteeringNeighbour] = Field(
        description="The successes offered as the prior (same site and command, above the similarity "
        "gate); the policy drops those that disagree with the others when agreement is configured."
    )


class PolicyInfo(BaseModel):
    """What the serving policy takes and gives: what a client must send, and how to execute a chunk."""

    checkpoint_id: str = Field(description="The base checkpoint.")
    encoder_id: str = Field(description="The frozen encoder whose embeddings the memory stores.")
    image_size: int = Field(description="Frames are resized to this square size (pixels) before encoding.")
    state_dim: int = Field(
        description="Values of the proprioceptive state a query or demonstration may send; 0: none."
    )
    action_dim: int = Field(description=f"Values per action ({ACTION_COLUMNS}).")
    chunk_size: int = Field(description="H, actions per chunk.")
    execute_steps: int = Field(description="Actions of a chunk to execute before the next query.")


class ActResponse(BaseModel):
    actions: list[list[float]] = Field(
        description=f"The de-normalised action chunk, H x {ACTION_DIM} ({ACTION_COLUMNS})."
    )
    chunk_size: int = Field(description="H, the number of actions in the chunk.")
    execute_steps: int = Field(
        description="How many of the chunk's actions the policy was trained to execute before the next "
        "query (receding horizon); the client may execute fewer."
    )
    adapter_id: str | None = Field(description="The LoRA adapter that computed this chunk; null: the base.")
    checkpoint_id: str = Field(description="The base checkpoint.")
    episode_id: str | None = None
    step_index: int | None = None
    route: RouteInfo = Field(description="For which site the adapter served, and how it was chosen.")
    steering: SteeringInfo | None = Field(
        None, description="The stored successes that steered this chunk; null: not steered."
    )
    batch_size: int = Field(description="Requests that shared this forward pass (dynamic batching).")
    timing: StageTimings


class OutcomeRequest(StrictModel):
    """How an episode ended and what the robot executed; labels come from the executed actions."""

    # Strict: a label decides the buffer, so "yes", 1 or "true" are refused rather than coerced.
    success: StrictBool = Field(description="Whether the episode succeeded: success or failure buffer.")
    executed_actions: list[list[float]] = Field(
        min_length=1,
        max_length=100_000,
        description=f"Every action executed, in order, T x {ACTION_DIM} ({ACTION_COLUMNS}). The "
        "experience of a query at step s is labelled with actions s..s+H-1 (the last action repeated "
        "past the end).",
    )
    task: str = Field(min_length=1, max_length=200, description="Task name, e.g. `mug_on_plate`.")
    domain: str | None = Field(
        None, min_length=1, max_length=200, description="Environment variant; default: the service's."
    )

    @field_validator("executed_actions")
    @classmethod
    def _rows(cls, rows: list[list[float]]) -> list[list[float]]:
        return _check_action_rows(rows, "executed_actions")


class TriggerState(BaseModel):
    """The automatic adaptation trigger (paper 4.5): rolling success rate over the last N_w outcomes."""

    enabled: bool
    window: int = Field(description="N_w, outcomes in the rolling window (paper: 10).")
    threshold: float = Field(description="theta_adapt: adapt when the rate falls below it (paper: 0.8).")
    outcomes_in_window: int = Field(description="Outcomes counted so far (the rule needs a full window).")
    success_rate: float | None = Field(description="Successes / outcomes in the window; null when empty.")
    new_experiences: int = Field(description="Experiences written since the last adaptation was queued.")
    pending_job_id: str | None = Field(description="The automatic job queued or running, if any.")
    last_job_id: str | None = Field(description="The last job this trigger queued.")
    fires: bool = Field(
        False,
        description="The rule holds now (full window below theta_adapt, new data, no job pending): an "
        "enabled trigger queues a job on the next outcome; a disabled one leaves the decision to the caller.",
    )


class OutcomeResponse(BaseModel):
    episode_id: str
    buffer: BufferName = Field(description="Where the experiences went.")
    experience_ids: list[int] = Field(description="Ids in the memory service, one per stored query step.")
    skipped_steps: list[int] = Field(
        description="Query steps with no executed action (step_index >= T): nothing to label them with."
    )
    adaptation_job_id: str | None = Field(description="The job this outcome triggered, if it did.")
    trigger: TriggerState


class DemonstrationRequest(StrictModel):
    """An expert demonstration: frames at some steps of the trajectory, and every expert action."""

    instruction: str = Field(min_length=1, max_length=4096)
    task: str = Field(min_length=1, max_length=200)
    domain: str | None = Field(None, min_length=1, max_length=200, description="Default: the service's.")
    frames: list[ImageField] = Field(
        min_length=1,
        max_length=MAX_DEMO_FRAMES,
        description="Camera frames, each a base64 PNG/JPEG or an `ImageIn`.",
    )
    actions: list[list[float]] = Field(
        min_length=1,
        max_length=100_000,
        description=f"The expert's actions, T x {ACTION_DIM} ({ACTION_COLUMNS}), one per control step.",
    )
    step_indices: list[int] | None = Field(
        None,
        description="The control step of each frame (strictly increasing, < T); default 0, 1, 2, ...",
    )
    states: list[list[float]] | None = Field(
        None, description="Proprioceptive state at each frame (one per frame), if the robot has one."
    )
    episode_id: str | None = Field(
        None, pattern=EPISODE_ID_PATTERN, description="Default: a new id (`demo-<uuid>`)."
    )

    @field_validator("actions")
    @classmethod
    def _rows(cls, rows: list[list[float]]) -> list[list[float]]:
        return _check_action_rows(rows, "actions")

    @model_validator(mode="after")
    def _aligned(self) -> DemonstrationRequest:
        steps = self.step_indices
        if steps is None:
            if len(self.frames) > len(self.actions):
                raise ValueError(
                    f"frames: {len(self.frames)} frames but only {len(self.actions)} actions; give "
                    "step_indices or one action per frame at least"
                )
        else:
            if len(steps) != len(self.frames):
                raise ValueError(f"step_indices: {len(steps)} values for {len(self.frames)} frames")
            if any(b <= a for a, b in zip(steps, steps[1:], strict=False)) or steps[0] < 0:
                raise ValueError("step_indices: expected non-negative, strictly increasing values")
            if steps[-1] >= len(self.actions):
                raise ValueError(
                    f"step_indices: {steps[-1]} is past the last action ({len(self.actions) - 1})"
                )
        if self.states is not None:
            if len(self.states) != len(self.frames):
                raise ValueError(f"states: {len(self.states)} states for {len(self.frames)} frames")
            for index, state in enumerate(self.states):
                _check_finite(state, f"states {index} value")
        return self


class DemonstrationResponse(BaseModel):
    episode_id: str
    experience_ids: list[int]
    adaptation_job_id: str | None = Field(None, description="The job it triggered, if it did.")


class AdaptationRequest(StrictModel):
    """Queue an adaptation (Algorithm 1) for a trainer worker."""

    method: AdaptationMethod = Field(
        "full",
        description="`full` ExpReS; ablations `no_contrastive` (-C: lambda = 0), `no_retrieval` (-R: uniform "
        "sampling from the buffers), `no_replay` (-E: current cycle's data only), `naive` (plain LoRA "
        "behaviour cloning on the new data).",
    )
    preset: AdaptationPreset = Field(
        "default",
        description="`default`: the hyper-parameters the base checkpoint carries (tuned for it); `paper`: "
        "the paper's recipe for a 7B OpenVLA. Overrides apply on top.",
    )
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description='Hyper-parameter overrides of the adaptation config, e.g. {"learning_rate": 1e-4, '
        '"steps": 300}; unknown names are refused with 422.',
    )
    episode_ids: list[str] | None = Field(
        None, max_length=100_000, description="Train on these episodes; null: the current cycle's data."
    )
    activate: bool = Field(True, description="Activate the adapter when it passes the forgetting gate.")
    site: str | None = Field(
        None,
        min_length=1,
        max_length=200,
        description="The site to adapt for; null: the one site of the anchors (422 if they span several).",
    )
    exclusive: bool = Field(
        False, description="Refuse with 409 when another adaptation is queued or running."
    )


class AdaptationProgress(BaseModel):
    step: int
    total: int = Field(description="0 while unknown.")
    fraction: float | None = Field(description="step / total, null while the total is unknown.")
    message: str | None = None


class AdaptationJob(BaseModel):
    """An adaptation job as the queue in the memory service holds it."""

    id: str
    state: JobState
    site: str | None = Field(None, description="The site the job adapts for.")
    method: AdaptationMethod
    preset: AdaptationPreset = "default"
    overrides: dict[str, Any]
    episode_ids: list[str] | None
    activate: bool
    progress: AdaptationProgress
    metrics: dict[str, Any] = Field(
        description="Losses (bc, thcl, total), `triplet_fraction` (batches that took the triplet branch), "
        "`wall_time_s`, gate scores, as the worker reports them."
    )
    adapter_id: str | None = Field(description="The adapter it published, once succeeded.")
    gate: dict[str, Any] | None = Field(
        description="Forgetting gate: `passed`, base/candidate/current scores, epsilon, `reason`."
    )
    error: str | None = None
    attempts: int = Field(
        description="Times a worker claimed it (a lease that ran out lets another claim it)."
    )
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None


class AdaptationList(BaseModel):
    items: list[AdaptationJob]


class AdapterInfo(BaseModel):
    id: str
    created_at: datetime
    job_id: str | None
    method: AdaptationMethod | None
    base_checkpoint_id: str
    encoder_id: str
    metrics: dict[str, Any]
    gate_passed: bool | None = Field(description="The trainer's forgetting gate verdict; null if not gated.")
    compatible: bool = Field(description="Trained for this service's base checkpoint and encoder.")
    site: str = Field(description="The site it was trained for; it serves only there.")
    active: bool = Field(description="The active adapter of its site.")
    canary: bool = Field(False, description="The candidate of its site's running canary.")
    loaded: bool = Field(description="Held in this service's memory (activation is instant).")


class SiteServing(BaseModel):
    site: str
    active_adapter_id: str | None = Field(description="Serves the site; null: the base model.")
    canary: Canary | None = Field(None, description="The site's running canary, if any.")


class AdapterList(BaseModel):
    items: list[AdapterInfo]
    active_adapter_id: str | None = Field(
        description="The default site's adapter; null: the base model (or a key bound to another site)."
    )
    sites: list[SiteServing] = Field(
        default_factory=list, description="What serves at every site (a site-bound key: its own)."
    )


class ActivationResponse(BaseModel):
    site: str = Field(description="The site whose adapter changed.")
    active_adapter_id: str | None = Field(description="Serving the site from now on; null: the base model.")
    previous_adapter_id: str | None
    swap_ms: float = Field(description="Time the load and trace held the batcher (between two batches).")


class DeactivateSite(StrictModel):
    site: str | None = Field(
        None, min_length=1, max_length=200, description="The site back to the base; null: every site."
    )


class OpenVLAActRequest(BaseModel):
    """`POST /act` (OpenVLA `deploy.py`): a json_numpy body `{"image": uint8 HxWx3, "instruction": str}`,
    or `{"encoded": "<that body as a json_numpy string>"}`. The answer is one 7-D action (the chunk's
    first), json_numpy-encoded the same way the request was. `unnorm_key` is accepted and ignored: the
    statistics travel with the checkpoint."""

    image: Any = Field(
        description='json_numpy array: {"__numpy__": base64, "dtype": "|u1", "shape": [H, W, 3]}.'
    )
    instruction: str
    unnorm_key: str | None = None
    site: str | None = Field(None, description="The robot's site (this project's extension); omit: routed.")


class TrainerStatus(BaseModel):
    """`GET /v1/worker` of a trainer worker (`expres serve trainer`, port 8002)."""

    worker_id: str
    state: Literal["starting", "idle", "running", "stopped"]
    job_id: str | None = Field(description="The job it is running, if any.")
    progress: AdaptationProgress
    jobs_succeeded: int
    jobs_failed: int
    jobs_abandoned: int = Field(description="Stopped because cancelled or because the lease was lost.")
    memory: str = Field(description="`ok`, or why the memory service (the queue) is unreachable.")
    checkpoint_id: str | None
