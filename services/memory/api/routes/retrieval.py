"""Retrieval and retrieval-augmented batch construction (paper 4.3)."""

from __future__ import annotations

from fastapi.responses import Response
from pydantic import BaseModel

from schemas.memory import BatchRequest, BatchResponse, RetrieveRequest, RetrieveResponse
from services.common.routing import api_router
from services.memory.api.deps import Store
from services.memory.retrieval import build_batches, retrieve

router = api_router(prefix="/v1", tags=["retrieval"])


@router.post(
    "/retrieve",
    response_model=RetrieveResponse,
    summary="Top-k similar experiences per buffer for each query, with weights and sampling probabilities.",
)
def retrieve_experiences(request: RetrieveRequest, store: Store) -> Response:
    return _json(retrieve(store, request))


@router.post(
    "/batches",
    response_model=BatchResponse,
    summary="For each anchor: anchor + sample(R_s, n_success) + sample(R_f, n_failure), with full records.",
)
def batches(request: BatchRequest, store: Store) -> Response:
    return _json(build_batches(store, request))


def _json(answer: BaseModel) -> Response:
    # Serialised directly: FastAPI would validate the model it was just built from a second time
    # (for a batch, every record's embedding and action chunk again).
    return Response(content=answer.model_dump_json(), media_type="application/json")
