"""Episode outcomes and expert demonstrations: both become experiences in the memory service."""

from __future__ import annotations

from typing import Annotated

from fastapi import Path

from expres.schemas.common import ErrorResponse
from expres.schemas.inference import (
    EPISODE_ID_PATTERN,
    DemonstrationRequest,
    DemonstrationResponse,
    OutcomeRequest,
    OutcomeResponse,
)
from expres.services.common.auth import CurrentCaller, admits
from expres.services.common.routing import api_router
from expres.services.inference.api.deps import Service

router = api_router(tags=["experiences"])

WRITE_ERRORS: dict[int | str, dict[str, object]] = {
    503: {
        "model": ErrorResponse,
        "description": "Memory service unreachable: nothing stored, retry after Retry-After.",
    },
}


@router.post(
    "/v1/episodes/{episode_id}/outcome",
    status_code=201,
    response_model=OutcomeResponse,
    summary="How the episode ended + the actions executed -> its experiences (success or failure buffer).",
    responses={
        404: {"model": ErrorResponse, "description": "No /v1/act call named this episode, or it expired."},
        409: {"model": ErrorResponse, "description": "The episode already reported its outcome."},
        **WRITE_ERRORS,
    },
)
@admits("robot", "operator", limit="write")
async def report_outcome(
    episode_id: Annotated[str, Path(pattern=EPISODE_ID_PATTERN)],
    request: OutcomeRequest,
    service: Service,
    caller: CurrentCaller,
) -> OutcomeResponse:
    if caller.site is not None:  # stored under the key's site, whatever the robot leaves out
        request = request.model_copy(update={"domain": caller.site_for(request.domain, "domain")})
    return await service.outcome(episode_id, request, bound_site=caller.site)


@router.post(
    "/v1/demonstrations",
    status_code=201,
    response_model=DemonstrationResponse,
    summary="An expert demonstration -> encoded and stored as successes with source `demonstration`.",
    responses={
        409: {"model": ErrorResponse, "description": "The episode id is already stored."},
        **WRITE_ERRORS,
    },
)
@admits("robot", "operator", limit="write")
async def add_demonstration(
    request: DemonstrationRequest, service: Service, caller: CurrentCaller
) -> DemonstrationResponse:
    if caller.site is not None:
        request = request.model_copy(update={"domain": caller.site_for(request.domain, "domain")})
    return await service.demonstration(request)
