"""Route dependencies: the service core the lifespan put on `app.state`.

`async` on purpose: FastAPI runs a plain `def` dependency on a worker thread, a hop that cost more than
the dependency itself on every request.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from expres.services.common.exceptions import UnavailableError
from expres.services.inference.service import InferenceService


async def get_service(request: Request) -> InferenceService:
    service = getattr(request.app.state, "service", None)
    if service is None:
        raise UnavailableError("the inference service is still loading its policy")
    assert isinstance(service, InferenceService)
    return service


Service = Annotated[InferenceService, Depends(get_service)]
