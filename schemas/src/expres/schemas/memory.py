"""Contracts of the memory service: experiences, retrieval, retrieval-augmented batches, cycles, stats.

An experience is one query step of an episode (paper 4.1): the frozen encoder's embedding of the frame,
the instruction, the action chunk that labels it (H x 7) and whether the episode succeeded. Successes
live in the success buffer, failures in the failure buffer; an experience pushed out of its full buffer
(FIFO) is archived: kept in the database, no longer retrieved.
"""

from __future__ import annotations

import base64
import binascii
import math
from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field, StrictBool, field_validator, model_validator

from expres.schemas.common import CYCLE_MAX, SQLITE_INT_MAX, StoredId, StrictModel

ACTION_DIM = 7
ACTION_COLUMNS = "dx, dy, dz, droll, dpitch, dyaw, gripper"
DEFAULT_EMBEDDING_DIM = 1024
# The paper's compression baseline: one raw 224x224 RGB uint8 frame.
RAW_IMAGE_BYTES = 224 * 224 * 3

Source = Literal["demonstration", "policy"]
BufferName = Literal["success", "failure"]
BUFFER_NAMES: tuple[BufferName, ...] = ("success", "failure")
Placement = Literal["success", "failure", "archived"]


def _check_finite(values: list[float], what: str) -> list[float]:
    for index, value in enumerate(values):
        if not math.isfinite(value):
            raise ValueError(f"{what} [{index}] is {value}; expected a finite number")
    return values


def _check_action_rows(rows: list[list[float]]) -> list[list[float]]:
    for row_index, row in enumerate(rows):
        if len(row) != ACTION_DIM:
            raise ValueError(
                f"row {row_index} has {len(row)} values; expected {ACTION_DIM} ({ACTION_COLUMNS}), "
                f"i.e. a chunk of shape H x {ACTION_DIM}"
            )
        _check_finite(row, f"row {row_index} value")
    return rows


class ExperienceLabels(StrictModel):
    """What labels an embedding: everything of an experience except the embedding and its encoder."""

    instruction: str = Field(max_length=4096, description="The natural-language command.")
    instruction_tokens: list[int] = Field(
        max_length=4096, description="Token ids of the instruction (the policy's tokenizer); may be empty."
    )
    task: str = Field(min_length=1, max_length=200, description="Task name, e.g. `mug_on_plate`.")
    domain: str = Field(min_length=1, max_length=200, description="Environment variant, e.g. `target`.")
    episode_id: str = Field(min_length=1, max_length=200, description="The episode this step belongs to.")
    step_index: int = Field(
        ge=0, le=SQLITE_INT_MAX, description="Step of the episode at which the frame was observed."
    )
    action_chunk: list[list[float]] = Field(
        min_length=1,
        max_length=1024,
        description=f"Action chunk H x {ACTION_DIM} ({ACTION_COLUMNS}): the label of this step; H >= 1.",
    )
    state: list[float] | None = Field(
        default=None, max_length=256, description="Optional proprioceptive state."
    )
    # Strict: a label decides the buffer, so "yes", 1 or "true" are refused rather than coerced.
    success: StrictBool = Field(
        description="Whether the episode succeeded: selects the success or failure buffer (a JSON boolean)."
    )
    source: Source = Field(
        default="policy", description="`demonstration` (expert) or `policy` (the robot's own try)."
    )

    @field_validator("instruction_tokens")
    @classmethod
    def _tokens_non_negative(cls, tokens: list[int]) -> list[int]:
        for index, token in enumerate(tokens):
            if not 0 <= token < 2**31:
                raise ValueError(f"token [{index}] is {token}; expected a token id in [0, 2^31)")
        return tokens

    @field_validator("action_chunk")
    @classmethod
    def _chunk_shape(cls, rows: list[list[float]]) -> list[list[float]]:
        return _check_action_rows(rows)

    @field_validator("state")
    @classmethod
    def _state_finite(cls, state: list[float] | None) -> list[float] | None:
        return None if state is None else _check_finite(state, "value")


FRAME_MIN_SIDE = 8
FRAME_MAX_SIDE = 256


class EncoderFrame(StrictModel):
    """The frame an embedding was computed from, as the encoder took it: uint8 RGB, row-major H x W x 3.

    Kept beside the embedding so that an adaptation can train the encoder on the site's own frames
    (the trainer's `encoder_lr`); retrieval and batches never read it.
    """

    height: int = Field(ge=FRAME_MIN_SIDE, le=FRAME_MAX_SIDE)
    width: int = Field(ge=FRAME_MIN_SIDE, le=FRAME_MAX_SIDE)
    data: str = Field(
        max_length=4 * (FRAME_MAX_SIDE * FRAME_MAX_SIDE * 3 + 2) // 3,
        description="Base64 of the height * width * 3 pixel bytes.",
    )

    @field_validator("data")
    @classmethod
    def _base64(cls, data: str) -> str:
        try:
            base64.b64decode(data, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise ValueError(f"expected standard base64 of the pixel bytes: {exc}") from exc
        return data

    @model_validator(mode="after")
    def _size(self) -> EncoderFrame:
        size = len(self.data) * 3 // 4 - self.data[-2:].count("=")
        expected = self.height * self.width * 3
        if size != expected:
            raise ValueError(
                f"data holds {size} bytes; a {self.height} x {self.width} x 3 uint8 frame has {expected}"
            )
        return self

    def pixel_bytes(self) -> bytes:
        return base64.b64decode(self.data)


class ExperienceIn(ExperienceLabels):
    """One experience to store. The embedding is normalised to unit norm on ingest (paper 4.1)."""

    embedding: list[float] = Field(
        min_length=1,
        description="Frame embedding from the frozen encoder; its length is the store's dimension.",
    )
    encoder_id: str = Field(
        min_length=1,
        max_length=200,
        description="Which frozen encoder produced the embedding; one per store.",
    )
    frame: EncoderFrame | None = Field(
        default=None,
        description="The frame the embedding was computed from (optional): what an adaptation that "
        "trains the encoder learns from. Stored apart from the embedding, deleted with it.",
    )


class Experience(ExperienceLabels):
    """A stored experience."""

    id: int
    encoder_id: str
    embedding: list[float] | None = Field(
        default=None, description="Unit-norm embedding; null unless requested."
    )
    placement: Placement = Field(description="`success` / `failure` buffer, or `archived` (evicted, kept).")
    cycle: int = Field(description="Adaptation cycle counter when the experience was inserted.")
    created_at: datetime


class InsertExperiencesRequest(StrictModel):
    items: list[ExperienceIn] = Field(min_length=1, max_length=10_000)
    new_episodes: bool = Field(
        False,
        description="Refuse the whole insert (409) if any of its episode ids is already stored, checked "
        "in the insert's own transaction: an episode is then written once, even by concurrent callers.",
    )


class InsertExperiencesResponse(BaseModel):
    ids: list[int] = Field(description="Ids of the inserted experiences, in request order.")
    archived_ids: list[int] = Field(
        description="Experiences evicted (FIFO) from a full buffer by this insert."
    )
    cycle: int


class DeleteResponse(BaseModel):
    deleted: int


class RetrievalFilters(StrictModel):
    """Restrict retrieval to experiences matching every given value."""

    task: str | None = None
    domain: str | None = None
    source: Source | None = None
    instruction: str | None = Field(
        default=None, max_length=4096, description="The exact command the experience was recorded with."
    )
    exclude_ids: list[StoredId] = Field(
        default_factory=list, max_length=10_000, description="Never retrieved."
    )
    exclude_episode_ids: list[str] = Field(default_factory=list, max_length=10_000)


class RetrieveRequest(StrictModel):
    """Top-k by inner product of unit vectors (= cosine similarity), from each requested buffer."""

    queries: list[list[float]] = Field(min_length=1, max_length=1024, description="Query embeddings.")
    encoder_id: str = Field(min_length=1, max_length=200, description="Encoder that produced the queries.")
    k: int | None = Field(
        default=None,
        ge=1,
        le=1000,
        description="Hits per buffer. Default: the paper's min(5, |B|/10), at least 1, with |B| the number "
        "of experiences in that buffer passing the filters. A larger k is clamped to |B|.",
    )
    buffers: list[BufferName] = Field(default_factory=lambda: list(BUFFER_NAMES), min_length=1)
    filters: RetrievalFilters = Field(default_factory=RetrievalFilters)
    include_records: bool = Field(
        default=False, description="Return each hit's full record (with embedding)."
    )
    include_embeddings: bool = Field(
        default=True,
        description="With `include_records`: whether the records carry their embeddings (false: a much "
        "smaller answer when only the labels, e.g. the action chunks, are wanted).",
    )


class RetrievedExperience(BaseModel):
    id: int
    similarity: float = Field(description="Cosine similarity to the query, in [-1, 1].")
    weight: float = Field(description="Temporal weight exp(-lambda * (current cycle - insert cycle)).")
    probability: float = Field(
        description="p_i = max(sim_i, 0) w_i / sum_j max(sim_j, 0) w_j over the hits of this buffer; if no "
        "hit has a positive similarity, p_i = w_i / sum_j w_j."
    )
    task: str
    domain: str
    episode_id: str
    step_index: int
    record: Experience | None = None


class BufferHits(BaseModel):
    k: int = Field(description="The k used for this buffer (after the default rule or clamping).")
    size: int = Field(description="|B|: experiences in the buffer that passed the filters.")
    hits: list[RetrievedExperience]


class QueryResult(BaseModel):
    success: BufferHits | None = None
    failure: BufferHits | None = None


class RetrieveResponse(BaseModel):
    results: list[QueryResult] = Field(description="One per query, in request order.")
    cycle: int


class InlineAnchor(ExperienceLabels):
    """An anchor that is not stored (e.g. the current observation): its embedding and labels."""

    embedding: list[float] = Field(min_length=1)


class BatchRequest(StrictModel):
    """Retrieval-augmented batches (paper 4.3): for each anchor, the anchor plus `n_success` samples from
    its top-k successes and `n_failure` from its top-k failures, drawn by p_i, plus `n_replay` successes
    of earlier cycles drawn uniformly (experience replay of what the policy already knew)."""

    encoder_id: str = Field(min_length=1, max_length=200)
    anchor_ids: list[StoredId] = Field(default_factory=list, max_length=4096, description="Stored anchors.")
    anchors: list[InlineAnchor] = Field(
        default_factory=list, max_length=4096, description="Unstored anchors."
    )
    n_success: int = Field(default=3, ge=0, le=100)
    n_failure: int = Field(default=2, ge=0, le=100)
    k: int | None = Field(
        default=None, ge=1, le=1000, description="Top-k per buffer; default the paper's rule."
    )
    retrieval: bool = Field(
        default=True,
        description="False (ablation -R): sample uniformly from the whole buffer instead of top-k by p_i.",
    )
    replay: bool = Field(
        default=True,
        description="False (ablation -E): draw only experiences inserted in `replay_cycle` or later.",
    )
    replay_cycle: int | None = Field(
        default=None,
        ge=0,
        le=CYCLE_MAX,
        description="The anchors' first cycle: with replay off nothing older is drawn, and `n_replay` "
        "draws from the cycles before it; default current.",
    )
    n_replay: int = Field(
        default=0,
        ge=0,
        le=100,
        description="Successes inserted before `replay_cycle` drawn uniformly per anchor (none when replay "
        "is off): they keep earlier tasks and sites in L_BC.",
    )
    same_task: bool = Field(
        default=False,
        description="Retrieve only experiences of the anchor's own task (successes and failures alike).",
    )
    exclude_same_episode: bool = Field(default=False, description="Never draw from the anchor's own episode.")
    filters: RetrievalFilters = Field(default_factory=RetrievalFilters)
    seed: int | None = Field(
        default=None, ge=0, le=SQLITE_INT_MAX, description="Same seed and same store: same batches."
    )


class SampledExperience(BaseModel):
    record: Experience = Field(description="The full record, embedding included.")
    similarity: float | None = Field(description="Similarity to the anchor; null for uniform sampling.")
    weight: float
    probability: float = Field(description="Probability it had of being drawn first.")


class AnchorBatch(BaseModel):
    anchor: Experience | None = Field(description="The stored anchor (null for an inline anchor).")
    successes: list[SampledExperience]
    failures: list[SampledExperience]
    replayed: list[SampledExperience] = Field(
        default_factory=list, description="Uniform draws from earlier cycles (`n_replay`)."
    )


class BatchResponse(BaseModel):
    batches: list[AnchorBatch] = Field(description="Stored anchors first (request order), then inline ones.")
    cycle: int
    seed: int = Field(description="The seed used (drawn at random when not given).")


# With frames of at most 256 x 256 an answer stays under ~17 MB of JSON (80 x 80: 1.6 MB).
FRAMES_PER_REQUEST = 64


class FramesRequest(StrictModel):
    """The stored frames of some experiences (the trainer's input when the encoder learns)."""

    ids: list[StoredId] = Field(min_length=1, max_length=FRAMES_PER_REQUEST)


class StoredFrame(BaseModel):
    id: int
    frame: EncoderFrame


class FramesResponse(BaseModel):
    frames: list[StoredFrame] = Field(description="The requested ids that have a frame, in request order.")
    missing: list[int] = Field(
        description="Requested ids with no frame: not stored, or stored without one (request order)."
    )


class AdvanceCycleRequest(StrictModel):
    expected_cycle: int | None = Field(
        default=None,
        ge=0,
        le=CYCLE_MAX,
        description="If given, advance only when the counter equals it (409 otherwise): a safe retry.",
    )


class CycleResponse(BaseModel):
    cycle: int = Field(description="Adaptation cycles completed; experiences inserted now get this value.")


class BufferStats(BaseModel):
    count: int
    capacity: int


class StatsResponse(BaseModel):
    encoder_id: str | None
    embedding_dim: int
    embedding_dtype: str
    index_kind: str
    cycle: int
    buffers: dict[BufferName, BufferStats]
    archived: int
    frames: int = Field(
        default=0,
        description="Experiences stored with their frame (`ExperienceIn.frame`); 0 from a memory service "
        "that keeps none.",
    )
    total: int
    bytes_on_disk: int = Field(description="Database files (main + WAL) on disk.")
    bytes_per_experience: float = Field(
        description="Mean stored payload per experience: embedding + action chunk + tokens + state."
    )
    raw_bytes_per_experience: float = Field(
        description="The same experience kept raw: a 224x224x3 uint8 image plus its actions and tokens."
    )
    compression_ratio: float | None = Field(
        description="raw_bytes_per_experience / bytes_per_experience; null while the store is empty."
    )
    embedding_compression_ratio: float = Field(
        description="150528 image bytes / embedding bytes (paper: 36.7:1 for 1024 float32)."
    )
