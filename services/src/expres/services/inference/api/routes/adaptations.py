"""Adaptation jobs (Algorithm 1), proxied to the job queue in the memory service, and the trigger."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Query

from expres.schemas.common import ErrorResponse
from expres.schemas.inference import AdaptationJob, AdaptationList, AdaptationRequest, TriggerState
from expres.services.common.auth import CurrentCaller, admits
from expres.services.common.exceptions import NotFoundError
from expres.services.common.routing import api_router
from expres.services.inference.api.deps import Service

router = api_router(tags=["adaptations"])
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorResponse, "description": "Unknown job id."}}


@router.post(
    "/v1/adaptations",
    status_code=202,
    response_model=AdaptationJob,
    summary="Queue an adaptation; a trainer worker runs it. Poll GET /v1/adaptations/{id}.",
    responses={
        409: {"model": ErrorResponse, "description": "`exclusive` and another job is queued or running."}
    },
)
@admits("operator")
async def create_adaptation(request: AdaptationRequest, service: Service) -> AdaptationJob:
    return await service.create_adaptation(request)


@router.get("/v1/adaptations", response_model=AdaptationList, summary="Adaptation jobs, newest first.")
@admits("robot", "operator")
async def list_adaptations(
    service: Service,
    caller: CurrentCaller,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    site: Annotated[str | None, Query(min_length=1, max_length=200, description="Only this site's.")] = None,
) -> AdaptationList:
    return await service.adaptations(limit, caller.site_for(site, "query.site"))


@router.get(
    "/v1/adaptation-trigger",
    response_model=TriggerState,
    summary="The automatic trigger: rolling success rate over the last N_w outcomes against theta_adapt.",
)
@admits("robot", "operator")
async def trigger_state(service: Service) -> TriggerState:
    return service.trigger.state()


@router.get(
    "/v1/adaptations/{job_id}",
    response_model=AdaptationJob,
    summary="State, progress, metrics and resulting adapter of a job.",
    responses=NOT_FOUND,
)
@admits("robot", "operator")
async def get_adaptation(job_id: str, service: Service, caller: CurrentCaller) -> AdaptationJob:
    job = await service.adaptation(job_id)
    if not caller.sees(job.site):
        # Worded as the memory answers an id that names nothing (forwarded for a real miss): no hint.
        raise NotFoundError(f"job {job_id!r} not found")
    return job


@router.delete(
    "/v1/adaptations/{job_id}",
    response_model=AdaptationJob,
    summary="Cancel a queued or running job (a running worker stops at its next heartbeat).",
    responses={**NOT_FOUND, 409: {"model": ErrorResponse, "description": "The job already finished."}},
)
@admits("operator")
async def cancel_adaptation(job_id: str, service: Service) -> AdaptationJob:
    return await service.cancel_adaptation(job_id)
