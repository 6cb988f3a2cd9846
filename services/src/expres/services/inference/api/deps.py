"""Route dependencies: the service core the lifespan put on `app.state`.

`async` on purpose: FastAPI runs a plain `def` dependency on a worker thread, a hop that cost more than
the dependency itself on every request.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from starlette.requests import HTTPConnection

from expres.services.common.exceptions import UnavailableError
from expres.services.inference.service import InferenceService


def loaded_service(connection: HTTPConnection) -> InferenceService:
    """The service core of a request or a websocket; 503 while the lifespan still loads the policy."""
    service = getattr(connection.app.state, "service", None)
    if service is None:
        raise UnavailableError("the inference service is still loading its policy")
    assert isinstance(service, InferenceService)
    return service


async def get_service(request: Request) -> InferenceService:
    return loaded_service(request)


Service = Annotated[InferenceService, Depends(get_service)]
