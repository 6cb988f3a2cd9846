"""`POST /v1/act` (this project's contract) and `POST /act` (OpenVLA's deploy.py contract)."""

from __future__ import annotations

import json
from typing import Any

import json_numpy
import numpy as np
from fastapi import Request
from fastapi.responses import Response

from expres.schemas.inference import ActRequest, ActResponse, OpenVLAActRequest, PolicyInfo
from expres.services.common.auth import CurrentCaller, admits
from expres.services.common.exceptions import InvalidInputError
from expres.services.common.routing import api_router, direct, model_response
from expres.services.inference.api.deps import Service
from expres.services.inference.images import check_pixels

router = api_router(tags=["act"])


@router.post(
    "/v1/act",
    response_model=ActResponse,
    summary="The action chunk (H x 7) for a frame and an instruction, with the adapter that computed it.",
)
@admits("robot", "operator", limit="act")
@direct
async def act(request: ActRequest, service: Service, caller: CurrentCaller) -> Response:
    if caller.site is not None:  # a robot bound to a site acts there, whatever it names
        request = request.model_copy(update={"site": caller.site_for(request.site)})
    return model_response(await service.act(request, request.image, bound_site=caller.site))


@router.get(
    "/v1/policy",
    response_model=PolicyInfo,
    summary="The serving policy's inputs and outputs: frame size, state size, action chunk.",
)
@admits("robot", "operator")
async def policy_info(service: Service) -> PolicyInfo:
    return service.policy_info()


@router.post(
    "/act",
    summary="OpenVLA deploy.py contract: json_numpy {image, instruction} -> one 7-D action.",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": OpenVLAActRequest.model_json_schema()}},
        }
    },
    response_description='json_numpy array {"__numpy__": ..., "dtype": "<f4", "shape": [7]} (a JSON '
    "string of it when the request was double-encoded).",
)
@admits("robot", "operator", limit="act")
async def act_openvla(request: Request, service: Service, caller: CurrentCaller) -> Response:
    payload, double_encoded = _openvla_payload(await request.body())
    limit = service.settings.max_image_pixels
    pixels = check_pixels(payload["image"], "image", limit)
    site = caller.site_for(payload.get("site"))
    chunk = await service.act_pixels(pixels, payload["instruction"], site)
    action = np.asarray(chunk[0], dtype=np.float32)
    encoded = json_numpy.dumps(action)
    content = json.dumps(encoded) if double_encoded else encoded
    return Response(content=content, media_type="application/json")


def _openvla_payload(body: bytes) -> tuple[dict[str, Any], bool]:
    try:
        payload = json_numpy.loads(body)
    except (ValueError, TypeError, KeyError) as exc:
        raise InvalidInputError("body", f"not a JSON (json_numpy) object: {exc}") from exc
    if not isinstance(payload, dict):
        raise InvalidInputError(
            "body", f"expected an object with image and instruction, got {type(payload).__name__}"
        )
    double_encoded = "encoded" in payload
    if double_encoded:
        if len(payload) != 1:
            raise InvalidInputError("body", "an `encoded` payload must have no other fields")
        if not isinstance(payload["encoded"], str):
            raise InvalidInputError("encoded", "expected the json_numpy payload as a string")
        try:
            payload = json_numpy.loads(payload["encoded"])
        except (ValueError, TypeError, KeyError) as exc:
            raise InvalidInputError("encoded", f"not a json_numpy object: {exc}") from exc
        if not isinstance(payload, dict):
            raise InvalidInputError("encoded", "expected an object with image and instruction")
    for field in ("image", "instruction"):
        if field not in payload:
            raise InvalidInputError(field, "field required")
    if not isinstance(payload["instruction"], str):
        raise InvalidInputError("instruction", "expected a string")
    site = payload.get("site")
    if site is not None and (not isinstance(site, str) or not 1 <= len(site) <= 200):
        raise InvalidInputError("site", "expected a site name (1-200 characters)")
    return payload, double_encoded
