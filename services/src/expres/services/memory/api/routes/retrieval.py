"""Retrieval and retrieval-augmented batch construction (paper 4.3)."""

from __future__ import annotations

from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from expres.schemas.memory import BatchRequest, BatchResponse, RetrieveRequest, RetrieveResponse
from expres.services.common.auth import admits
from expres.services.common.errors import declared
from expres.services.common.routing import api_router, direct, model_response
from expres.services.memory.api.deps import Store
from expres.services.memory.retrieval import build_batches, retrieve, runs_inline

router = api_router(prefix="/v1", tags=["retrieval"])


@router.post(
    "/retrieve",
    response_model=RetrieveResponse,
    summary="Top-k similar experiences per buffer for each query, with weights and sampling probabilities.",
)
@admits("service", "operator")
@direct
async def retrieve_experiences(request: RetrieveRequest, store: Store) -> Response:
    if runs_inline(store, request):
        return model_response(retrieve(store, request))
    return model_response(await run_in_threadpool(retrieve, store, request))


@router.post(
    "/batches",
    response_model=BatchResponse,
    summary="For each anchor: anchor + sample(R_s, n_success) + sample(R_f, n_failure), with full records.",
    responses=declared({404: "An anchor id names no stored experience."}),
)
@admits("service", "operator")
def batches(request: BatchRequest, store: Store) -> Response:
    return model_response(build_batches(store, request))
