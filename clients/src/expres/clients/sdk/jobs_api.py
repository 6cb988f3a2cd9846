"""Call builders of the memory service's job queue and adapter registry (schemas/src/expres/schemas/jobs.py).

Retried (idempotent): reads, heartbeats (renewing a lease twice is renewing it), cancel, activate,
deactivate, delete, canary outcomes (counted once per episode), promote and roll back. Not retried: job creation, claims (a lost answer would leave a claimed job no
worker knows about until its lease runs out), complete, fail and uploads.
"""

from __future__ import annotations

from typing import Any

from expres.clients.sdk.transport import (
    Call,
    json_body,
    parse_as,
    path_segment,
    query,
    read_bytes,
    read_nothing,
    request_model,
)
from expres.schemas.common import Page
from expres.schemas.defaults import DEFAULT_SITE
from expres.schemas.jobs import (
    ActiveAdapter,
    Adapter,
    AdapterUpload,
    CanaryOutcome,
    CanaryRule,
    CanaryStart,
    ClaimRequest,
    ClaimResponse,
    CompleteRequest,
    DeactivateRequest,
    FailRequest,
    HeartbeatRequest,
    HeartbeatResponse,
    Job,
    JobCreate,
    JobProgress,
    JobState,
    SiteAdapters,
    SiteMap,
)

# Uploads and downloads move whole adapters (tens of MB): more time than an ordinary call.
TRANSFER_TIMEOUT_S = 300.0


def create_job(request: JobCreate | None = None, **fields: Any) -> Call[Job]:
    body = request_model(JobCreate, request, fields)
    return Call("POST", "/v1/jobs", parse_as(Job), content=json_body(body))


def get_job(job_id: str) -> Call[Job]:
    return Call("GET", f"/v1/jobs/{path_segment(job_id)}", parse_as(Job))


def list_jobs(
    state: JobState | None = None,
    cursor: str | None = None,
    limit: int | None = None,
    site: str | None = None,
) -> Call[Page[Job]]:
    params = query(state=state, cursor=cursor, limit=limit, site=site)
    return Call("GET", "/v1/jobs", parse_as(Page[Job]), params=params)


def claim_job(worker_id: str, lease_s: float = 60.0) -> Call[ClaimResponse]:
    body = ClaimRequest(worker_id=worker_id, lease_s=lease_s)
    return Call("POST", "/v1/jobs/claim", parse_as(ClaimResponse), content=json_body(body))


def heartbeat(
    job_id: str,
    worker_id: str,
    progress: JobProgress | None = None,
    metrics: dict[str, Any] | None = None,
    lease_s: float | None = None,
) -> Call[HeartbeatResponse]:
    body = HeartbeatRequest(worker_id=worker_id, progress=progress, metrics=metrics, lease_s=lease_s)
    path = f"/v1/jobs/{path_segment(job_id)}/heartbeat"
    return Call("POST", path, parse_as(HeartbeatResponse), content=json_body(body), idempotent=True)


def complete_job(
    job_id: str, worker_id: str, result: dict[str, Any] | None = None, metrics: dict[str, Any] | None = None
) -> Call[Job]:
    body = CompleteRequest(worker_id=worker_id, result=result or {}, metrics=metrics or {})
    return Call("POST", f"/v1/jobs/{path_segment(job_id)}/complete", parse_as(Job), content=json_body(body))


def fail_job(
    job_id: str, worker_id: str, error: str, retry: bool = False, metrics: dict[str, Any] | None = None
) -> Call[Job]:
    body = FailRequest(worker_id=worker_id, error=error, retry=retry, metrics=metrics or {})
    return Call("POST", f"/v1/jobs/{path_segment(job_id)}/fail", parse_as(Job), content=json_body(body))


def cancel_job(job_id: str) -> Call[Job]:
    return Call("POST", f"/v1/jobs/{path_segment(job_id)}/cancel", parse_as(Job), idempotent=True)


def upload_adapter(upload: AdapterUpload) -> Call[Adapter]:
    return Call(
        "POST", "/v1/adapters", parse_as(Adapter), content=json_body(upload), timeout=TRANSFER_TIMEOUT_S
    )


def list_adapters(site: str | None = None) -> Call[list[Adapter]]:
    return Call("GET", "/v1/adapters", parse_as(list[Adapter]), params=query(site=site))


def get_adapter(adapter_id: str) -> Call[Adapter]:
    return Call("GET", f"/v1/adapters/{path_segment(adapter_id)}", parse_as(Adapter))


def adapter_file(adapter_id: str, name: str) -> Call[bytes]:
    path = f"/v1/adapters/{path_segment(adapter_id)}/files/{path_segment(name)}"
    return Call("GET", path, read_bytes, timeout=TRANSFER_TIMEOUT_S)


def delete_adapter(adapter_id: str) -> Call[None]:
    return Call("DELETE", f"/v1/adapters/{path_segment(adapter_id)}", read_nothing)


def activate_adapter(adapter_id: str) -> Call[ActiveAdapter]:
    path = f"/v1/adapters/{path_segment(adapter_id)}/activate"
    return Call("POST", path, parse_as(ActiveAdapter), idempotent=True)


def deactivate_adapter(site: str | None = None) -> Call[ActiveAdapter]:
    body = DeactivateRequest(site=site)
    return Call(
        "POST", "/v1/adapters/deactivate", parse_as(ActiveAdapter), content=json_body(body), idempotent=True
    )


def active_adapter(site: str | None = DEFAULT_SITE) -> Call[ActiveAdapter]:
    """None: the server's choice (the site the key is bound to, else the default site)."""
    return Call("GET", "/v1/adapters/active", parse_as(ActiveAdapter), params=query(site=site))


def site_map() -> Call[SiteMap]:
    return Call("GET", "/v1/adapters/sites", parse_as(SiteMap))


def start_canary(adapter_id: str, rule: CanaryRule | None = None) -> Call[SiteAdapters]:
    body = CanaryStart(rule=rule or CanaryRule())
    path = f"/v1/adapters/{path_segment(adapter_id)}/canary"
    return Call("POST", path, parse_as(SiteAdapters), content=json_body(body))


def canary_outcome(outcome: CanaryOutcome) -> Call[SiteAdapters]:
    return Call(
        "POST",
        "/v1/adapters/canary/outcomes",
        parse_as(SiteAdapters),
        content=json_body(outcome),
        idempotent=True,
    )


def decide_canary(site: str, decision: str) -> Call[SiteAdapters]:
    verb = {"promoted": "promote", "rolled_back": "rollback"}[decision]
    path = f"/v1/adapters/sites/{path_segment(site)}/{verb}"
    return Call("POST", path, parse_as(SiteAdapters), idempotent=True)
