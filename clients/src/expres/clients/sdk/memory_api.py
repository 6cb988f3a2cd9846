"""Call builders of the memory service's experience, frame, retrieval, cycle, stats and health endpoints.

Pure functions: each returns the `Call` that `MemoryClient` / `AsyncMemoryClient` send. Read-only
POSTs (frames, retrieve, batches) are marked idempotent so that they are retried; inserts are not.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from typing_extensions import TypedDict

from expres.clients.sdk.transport import Call, json_body, parse_as, plain, query, request_model
from expres.schemas.common import Page
from expres.schemas.memory import (
    AdvanceCycleRequest,
    BatchRequest,
    BatchResponse,
    CycleResponse,
    DeleteResponse,
    Experience,
    ExperienceIn,
    FramesRequest,
    FramesResponse,
    InsertExperiencesRequest,
    InsertExperiencesResponse,
    Placement,
    RetrieveRequest,
    RetrieveResponse,
    Source,
    StatsResponse,
)


class ExperienceQuery(TypedDict, total=False):
    """Filters and paging of `list_experiences`; every filter left out matches everything."""

    task: str
    domain: str
    source: Source
    episode_id: str
    placement: Placement
    success: bool
    cycle: int
    min_cycle: int
    include_embedding: bool
    cursor: str
    limit: int


def insert_experiences(
    items: Sequence[ExperienceIn | dict[str, Any]], new_episodes: bool = False
) -> Call[InsertExperiencesResponse]:
    body = InsertExperiencesRequest.model_validate(
        {"items": [plain(item) for item in items], "new_episodes": new_episodes}
    )
    return Call("POST", "/v1/experiences", parse_as(InsertExperiencesResponse), content=json_body(body))


def get_experience(experience_id: int, include_embedding: bool = False) -> Call[Experience]:
    return Call(
        "GET",
        f"/v1/experiences/{int(experience_id)}",
        parse_as(Experience),
        params={"include_embedding": include_embedding},
    )


def list_experiences(filters: ExperienceQuery) -> Call[Page[Experience]]:
    return Call("GET", "/v1/experiences", parse_as(Page[Experience]), params=query(**filters))


def delete_experience(experience_id: int) -> Call[DeleteResponse]:
    return Call("DELETE", f"/v1/experiences/{int(experience_id)}", parse_as(DeleteResponse))


def delete_episode(episode_id: str) -> Call[DeleteResponse]:
    if not episode_id:
        raise ValueError("episode_id must not be empty (that would name no episode)")
    return Call("DELETE", "/v1/experiences", parse_as(DeleteResponse), params={"episode_id": episode_id})


def frames(ids: Sequence[int]) -> Call[FramesResponse]:
    body = FramesRequest(ids=[int(i) for i in ids])
    return Call(
        "POST", "/v1/experiences/frames", parse_as(FramesResponse), content=json_body(body), idempotent=True
    )


def retrieve(request: RetrieveRequest | None = None, **fields: Any) -> Call[RetrieveResponse]:
    body = request_model(RetrieveRequest, request, fields)
    return Call("POST", "/v1/retrieve", parse_as(RetrieveResponse), content=json_body(body), idempotent=True)


def batches(request: BatchRequest | None = None, **fields: Any) -> Call[BatchResponse]:
    body = request_model(BatchRequest, request, fields)
    return Call("POST", "/v1/batches", parse_as(BatchResponse), content=json_body(body), idempotent=True)


def advance_cycle(expected_cycle: int | None = None) -> Call[CycleResponse]:
    """With `expected_cycle` the advance happens at most once (409 otherwise), so it is retried; note
    that a Conflict after a retry can mean the lost first attempt did advance the counter."""
    body = AdvanceCycleRequest(expected_cycle=expected_cycle)
    return Call(
        "POST",
        "/v1/cycles",
        parse_as(CycleResponse),
        content=json_body(body),
        idempotent=expected_cycle is not None,
    )


def current_cycle() -> Call[CycleResponse]:
    return Call("GET", "/v1/cycles", parse_as(CycleResponse))


def stats() -> Call[StatsResponse]:
    return Call("GET", "/v1/stats", parse_as(StatsResponse))
