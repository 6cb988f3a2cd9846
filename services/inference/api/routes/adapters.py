"""LoRA adapters: list the registry, activate one (hot swap between two batches), back to the base."""

from __future__ import annotations

from expres.schemas.common import ErrorResponse
from expres.schemas.inference import ActivationResponse, AdapterList
from expres.services.common.routing import api_router
from expres.services.inference.api.deps import Service

router = api_router(prefix="/v1/adapters", tags=["adapters"])


@router.get("", response_model=AdapterList, summary="Adapters in the registry, with which one serves.")
async def list_adapters(service: Service) -> AdapterList:
    return await service.adapters.listing()


@router.post(
    "/deactivate",
    response_model=ActivationResponse,
    summary="Serve the base model again (persisted in the registry).",
)
async def deactivate(service: Service) -> ActivationResponse:
    return await service.adapters.deactivate()


@router.post(
    "/{adapter_id}/activate",
    response_model=ActivationResponse,
    summary="Serve this adapter from the next batch on; requests in flight finish on the previous one.",
    responses={
        404: {"model": ErrorResponse, "description": "Unknown adapter id."},
        409: {"model": ErrorResponse, "description": "The adapter was trained for another base or encoder."},
    },
)
async def activate(adapter_id: str, service: Service) -> ActivationResponse:
    return await service.adapters.activate(adapter_id)
