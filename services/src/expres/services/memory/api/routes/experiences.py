"""Experiences: batch insert, get, list with filters and pagination, their stored frames, delete by id
or by episode.

Routes are plain `def`: FastAPI runs them in its thread pool, so SQLite and numpy never block the
event loop.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Path, Query

from expres.schemas.common import CYCLE_MAX, SQLITE_INT_MAX, Page
from expres.schemas.memory import (
    DeleteResponse,
    Experience,
    FramesRequest,
    FramesResponse,
    InsertExperiencesRequest,
    InsertExperiencesResponse,
    Placement,
    Source,
)
from expres.services.common.auth import admits
from expres.services.common.errors import STORAGE_FULL, declared
from expres.services.common.routing import api_router
from expres.services.memory.api.deps import Store

router = api_router(prefix="/v1/experiences", tags=["experiences"])


@router.post(
    "",
    status_code=201,
    response_model=InsertExperiencesResponse,
    summary="Store a batch of experiences (durable when answered; FIFO eviction of full buffers).",
    responses=declared(
        {
            409: "An episode marked new is already stored.",
            **STORAGE_FULL,
        }
    ),
)
@admits("service", "operator", limit="write")
def insert_experiences(request: InsertExperiencesRequest, store: Store) -> InsertExperiencesResponse:
    return store.insert(request.items, new_episodes=request.new_episodes)


@router.get("", response_model=Page[Experience], summary="List experiences in insertion order.")
@admits("service", "operator")
def list_experiences(
    store: Store,
    task: str | None = None,
    domain: str | None = None,
    source: Source | None = None,
    episode_id: str | None = None,
    success: bool | None = None,
    placement: Annotated[Placement | None, Query(description="success / failure buffer, or archived")] = None,
    cycle: Annotated[int | None, Query(ge=0, le=CYCLE_MAX, description="Inserted in this cycle")] = None,
    min_cycle: Annotated[
        int | None, Query(ge=0, le=CYCLE_MAX, description="Inserted in this cycle or later")
    ] = None,
    include_embedding: bool = False,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    cursor: Annotated[str | None, Query(description="next_cursor of the previous page")] = None,
) -> Page[Experience]:
    return store.list(
        task=task,
        domain=domain,
        source=source,
        episode_id=episode_id,
        success=success,
        placement=placement,
        cycle=cycle,
        min_cycle=min_cycle,
        include_embedding=include_embedding,
        limit=limit,
        cursor=cursor,
    )


# Ahead of the `/{experience_id}` routes, so that a method added there later cannot capture `frames`.
@router.post(
    "/frames",
    response_model=FramesResponse,
    summary="The stored frames of up to 64 experiences (ids without one are listed as missing).",
)
@admits("service", "operator")
def experience_frames(request: FramesRequest, store: Store) -> FramesResponse:
    return store.frames(request.ids)


@router.get(
    "/{experience_id}",
    response_model=Experience,
    summary="One experience, embedding included.",
    responses=declared({404: "No experience with this id."}),
)
@admits("service", "operator")
def get_experience(
    experience_id: Annotated[int, Path(ge=0, le=SQLITE_INT_MAX)], store: Store, include_embedding: bool = True
) -> Experience:
    return store.get(experience_id, include_embedding=include_embedding)


@router.delete(
    "/{experience_id}",
    response_model=DeleteResponse,
    summary="Delete one experience.",
    responses=declared({404: "No experience with this id."}),
)
@admits("operator", audit=True)
def delete_experience(
    experience_id: Annotated[int, Path(ge=0, le=SQLITE_INT_MAX)], store: Store
) -> DeleteResponse:
    store.delete(experience_id)
    return DeleteResponse(deleted=1)


@router.delete(
    "",
    response_model=DeleteResponse,
    summary="Delete every experience of an episode.",
    responses=declared({404: "No experience of this episode is stored."}),
)
@admits("operator", audit=True)
def delete_episode(
    store: Store, episode_id: Annotated[str, Query(min_length=1, description="The episode to delete")]
) -> DeleteResponse:
    return DeleteResponse(deleted=store.delete_episode(episode_id))
