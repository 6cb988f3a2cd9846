"""The adaptation job queue (created by the inference service, run by trainer workers)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Query

from expres.schemas.common import Page
from expres.schemas.defaults import DEFAULT_SITE
from expres.schemas.jobs import (
    ClaimRequest,
    ClaimResponse,
    CompleteRequest,
    FailRequest,
    HeartbeatRequest,
    HeartbeatResponse,
    Job,
    JobCreate,
    JobState,
)
from expres.services.common.auth import CurrentCaller, admits
from expres.services.common.errors import declared
from expres.services.common.routing import api_router
from expres.services.memory.api.deps import Jobs, Store
from expres.services.memory.jobs import unknown_job, with_site

router = api_router(prefix="/v1/jobs", tags=["jobs"])


@router.post(
    "",
    status_code=201,
    response_model=Job,
    summary="Queue an adaptation job for one site (`spec.site`, or the one site of its anchors).",
    responses=declared(
        {
            409: "`exclusive` and another job is queued or running.",
            422: "The anchors span several sites and `spec.site` names none.",
        }
    ),
)
@admits("service", "operator", audit=True)
def create_job(request: JobCreate, jobs: Jobs, store: Store) -> Job:
    return jobs.create(with_site(request, store))


@router.get("", response_model=Page[Job], summary="Jobs, newest first.")
@admits("robot", "service", "operator")
def list_jobs(
    jobs: Jobs,
    caller: CurrentCaller,
    state: JobState | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    cursor: str | None = None,
    site: Annotated[
        str | None,
        Query(min_length=1, max_length=200, description="Only this site's jobs (a site-bound key: its own)."),
    ] = None,
) -> Page[Job]:
    return jobs.list(state=state, limit=limit, cursor=cursor, site=caller.site_for(site, "query.site"))


@router.post(
    "/claim",
    response_model=ClaimResponse,
    summary="Claim the oldest queued job with a lease (job null when the queue is empty).",
)
@admits("service")
def claim_job(request: ClaimRequest, jobs: Jobs) -> ClaimResponse:
    return ClaimResponse(job=jobs.claim(request.worker_id, request.lease_s))


@router.get(
    "/{job_id}",
    response_model=Job,
    summary="One job: state, progress, metrics, result.",
    responses=declared({404: "No job with this id."}),
)
@admits("robot", "service", "operator")
def get_job(job_id: str, jobs: Jobs, caller: CurrentCaller) -> Job:
    job = jobs.get(job_id)
    if not caller.sees(job.spec.site or DEFAULT_SITE):
        raise unknown_job(job_id)  # the answer to an id that names nothing: no hint that it exists
    return job


@router.post(
    "/{job_id}/heartbeat",
    response_model=HeartbeatResponse,
    summary="Renew the lease and report progress; `stop: true` when the job was cancelled; "
    "409 when this worker no longer holds the lease.",
    responses=declared({404: "No job with this id.", 409: "This worker no longer holds the lease."}),
)
@admits("service")
def heartbeat(job_id: str, request: HeartbeatRequest, jobs: Jobs) -> HeartbeatResponse:
    return jobs.heartbeat(job_id, request)


@router.post(
    "/{job_id}/complete",
    response_model=Job,
    summary="Mark the job succeeded with its result.",
    responses=declared({404: "No job with this id.", 409: "This worker no longer holds the lease."}),
)
@admits("service")
def complete_job(job_id: str, request: CompleteRequest, jobs: Jobs) -> Job:
    return jobs.complete(job_id, request)


@router.post(
    "/{job_id}/fail",
    response_model=Job,
    summary="Mark the job failed (or re-queue it with retry).",
    responses=declared({404: "No job with this id.", 409: "This worker no longer holds the lease."}),
)
@admits("service")
def fail_job(job_id: str, request: FailRequest, jobs: Jobs) -> Job:
    return jobs.fail(job_id, request)


@router.post(
    "/{job_id}/cancel",
    response_model=Job,
    summary="Cancel a queued or running job.",
    responses=declared({404: "No job with this id.", 409: "The job has already finished."}),
)
@admits("service", "operator", audit=True)
def cancel_job(job_id: str, jobs: Jobs) -> Job:
    return jobs.cancel(job_id)
