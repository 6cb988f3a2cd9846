"""The adaptation cycle counter (temporal weights) and the store's statistics."""

from __future__ import annotations

from expres.schemas.memory import AdvanceCycleRequest, CycleResponse, StatsResponse
from expres.services.common.auth import admits
from expres.services.common.errors import declared
from expres.services.common.routing import api_router
from expres.services.memory.api.deps import Store

router = api_router(prefix="/v1", tags=["cycles"])


@router.get("/cycles", response_model=CycleResponse, summary="The current adaptation cycle.")
@admits("service", "operator")
def current_cycle(store: Store) -> CycleResponse:
    return CycleResponse(cycle=store.cycle)


@router.post(
    "/cycles",
    response_model=CycleResponse,
    summary="Advance the cycle counter by one (the trainer, once per completed adaptation).",
    responses=declared({409: "The cycle is no longer `expected_cycle` (another adaptation advanced it)."}),
)
@admits("service", "operator", audit=True)
def advance_cycle(store: Store, request: AdvanceCycleRequest | None = None) -> CycleResponse:
    expected = request.expected_cycle if request is not None else None
    return CycleResponse(cycle=store.advance_cycle(expected))


@router.get("/stats", response_model=StatsResponse, tags=["stats"], summary="Counts, bytes and compression.")
@admits("service", "operator")
def stats(store: Store) -> StatsResponse:
    return store.stats()
