"""LoRA adapters per site: list the registry with what serves where, activate one for its site (loaded
and traced between two batches), a site back to the base, canaries (start, promote, roll back)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Query

from expres.schemas.inference import ActivationResponse, AdapterList, DeactivateSite, SiteServing
from expres.schemas.jobs import CanaryStart
from expres.services.common.auth import CurrentCaller, admits
from expres.services.common.errors import declared
from expres.services.common.routing import api_router
from expres.services.inference.api.deps import Service

router = api_router(prefix="/v1/adapters", tags=["adapters"])
_ADAPTER_ERRORS = declared(
    {404: "Unknown adapter id.", 409: "The adapter was trained for another base or encoder."}
)
_NO_CANARY = declared({404: "The site has no running canary."})


@router.get(
    "", response_model=AdapterList, summary="Adapters in the registry, with what serves at each site."
)
@admits("robot", "operator")
async def list_adapters(
    service: Service,
    caller: CurrentCaller,
    site: Annotated[str | None, Query(min_length=1, max_length=200, description="Only this site's.")] = None,
) -> AdapterList:
    return await service.adapters.listing(caller.site_for(site, "query.site"))


@router.post(
    "/deactivate",
    response_model=ActivationResponse,
    summary="Serve the base model again at one site (`site`), or at every site (no body, or `site` null).",
)
@admits("operator")
async def deactivate(service: Service, request: DeactivateSite | None = None) -> ActivationResponse:
    return await service.adapters.deactivate(None if request is None else request.site)


@router.post(
    "/{adapter_id}/activate",
    response_model=ActivationResponse,
    summary="Serve this adapter at its site from the next episode on; episodes in flight keep theirs.",
    responses=_ADAPTER_ERRORS,
)
@admits("operator")
async def activate(adapter_id: str, service: Service) -> ActivationResponse:
    return await service.adapters.activate(adapter_id)


@router.post(
    "/{adapter_id}/canary",
    response_model=SiteServing,
    summary="Start a canary: the adapter serves a share of its site's new episodes until their outcomes "
    "promote it or roll it back.",
    responses=_ADAPTER_ERRORS,
)
@admits("operator")
async def start_canary(adapter_id: str, service: Service, request: CanaryStart | None = None) -> SiteServing:
    return await service.adapters.start_canary(adapter_id, None if request is None else request.rule)


@router.post(
    "/sites/{site}/promote",
    response_model=SiteServing,
    summary="End the site's canary by hand: the candidate serves the site.",
    responses=_NO_CANARY,
)
@admits("operator")
async def promote(site: str, service: Service) -> SiteServing:
    return await service.adapters.decide_canary(site, "promoted")


@router.post(
    "/sites/{site}/rollback",
    response_model=SiteServing,
    summary="End the site's canary by hand: the incumbent keeps serving.",
    responses=_NO_CANARY,
)
@admits("operator")
async def rollback(site: str, service: Service) -> SiteServing:
    return await service.adapters.decide_canary(site, "rolled_back")
