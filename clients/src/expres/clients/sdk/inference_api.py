"""Call builders of the inference service (port 8000): act, outcomes, demonstrations, adaptations,
adapters, and the OpenVLA `POST /act` contract.

`/v1/act` is retried: the service keeps one frame per (episode, step), so a repeated query replaces
it. Outcomes, demonstrations and adaptation requests are writes and never retried.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import httpx
import numpy as np
from typing_extensions import Required, TypedDict

from expres.clients.sdk.images import Frame, WireFormat, encode_frame
from expres.clients.sdk.transport import Call, json_body, parse_as, path_segment, plain, query, request_model
from expres.schemas.inference import (
    ActivationResponse,
    ActRequest,
    ActResponse,
    AdaptationJob,
    AdaptationList,
    AdaptationRequest,
    AdapterList,
    DeactivateSite,
    DemonstrationRequest,
    DemonstrationResponse,
    OutcomeRequest,
    OutcomeResponse,
    PolicyInfo,
    SiteServing,
    TriggerState,
)
from expres.schemas.jobs import CanaryRule, CanaryStart

Array = np.ndarray | Sequence[Sequence[float]]
Vector = np.ndarray | Sequence[float]


def act(
    instruction: str,
    image: Frame,
    *,
    state: Vector | None = None,
    episode_id: str | None = None,
    step_index: int | None = None,
    record: bool = True,
    site: str | None = None,
    steer: bool | None = None,
    wire_format: WireFormat = "png",
) -> Call[ActResponse]:
    body = ActRequest(
        instruction=instruction,
        image=encode_frame(image, wire_format),
        state=plain(state),
        episode_id=episode_id,
        step_index=step_index,
        record=record,
        site=site,
        steer=steer,
    )
    return Call("POST", "/v1/act", parse_as(ActResponse), content=json_body(body), idempotent=True)


def act_openvla(
    image: np.ndarray, instruction: str, unnorm_key: str | None = None, double_encode: bool = False
) -> Call[np.ndarray]:
    """OpenVLA `deploy.py`: json_numpy `{"image", "instruction"}` -> one 7-D float32 action.
    `double_encode` sends the `{"encoded": "<json_numpy string>"}` form some OpenVLA clients use."""
    import json_numpy  # only this contract needs it

    payload: dict[str, Any] = {"image": np.asarray(image), "instruction": instruction}
    if unnorm_key is not None:
        payload["unnorm_key"] = unnorm_key
    content = json_numpy.dumps(payload)
    if double_encode:
        content = json.dumps({"encoded": content})
    return Call("POST", "/act", _numpy_answer, content=content.encode(), idempotent=True)


def _numpy_answer(response: httpx.Response) -> np.ndarray:
    import json_numpy

    value = json_numpy.loads(response.content)
    if isinstance(value, str):  # the answer to a double-encoded request is encoded the same way
        value = json_numpy.loads(value)
    return np.asarray(value)


def report_outcome(
    episode_id: str,
    *,
    success: bool,
    executed_actions: Array,
    task: str,
    domain: str | None = None,
) -> Call[OutcomeResponse]:
    # numpy's bool (what `info["success"]` of many environments is) is a boolean; "yes" or 1 are not.
    label = bool(success) if isinstance(success, np.bool_) else success
    body = OutcomeRequest(success=label, executed_actions=plain(executed_actions), task=task, domain=domain)
    path = f"/v1/episodes/{path_segment(episode_id)}/outcome"
    return Call("POST", path, parse_as(OutcomeResponse), content=json_body(body))


class Demonstration(TypedDict, total=False):
    """An expert demonstration: frames at `step_indices` (default 0, 1, ...) and every action (T x 7)."""

    instruction: Required[str]
    task: Required[str]
    frames: Required[Sequence[Frame]]
    actions: Required[Array]
    step_indices: Sequence[int]
    states: Array
    domain: str
    episode_id: str


def post_demonstration(demo: Demonstration, wire_format: WireFormat = "png") -> Call[DemonstrationResponse]:
    frames = [
        encode_frame(frame, wire_format, f"frames.{index}") for index, frame in enumerate(demo["frames"])
    ]
    body = DemonstrationRequest.model_validate(
        {**plain({k: v for k, v in demo.items() if k != "frames"}), "frames": frames}
    )
    return Call("POST", "/v1/demonstrations", parse_as(DemonstrationResponse), content=json_body(body))


def create_adaptation(request: AdaptationRequest | None = None, **fields: Any) -> Call[AdaptationJob]:
    body = request_model(AdaptationRequest, request, fields)
    return Call("POST", "/v1/adaptations", parse_as(AdaptationJob), content=json_body(body))


def get_adaptation(job_id: str) -> Call[AdaptationJob]:
    return Call("GET", f"/v1/adaptations/{path_segment(job_id)}", parse_as(AdaptationJob))


def list_adaptations(limit: int | None = None, site: str | None = None) -> Call[AdaptationList]:
    return Call("GET", "/v1/adaptations", parse_as(AdaptationList), params=query(limit=limit, site=site))


def cancel_adaptation(job_id: str) -> Call[AdaptationJob]:
    return Call("DELETE", f"/v1/adaptations/{path_segment(job_id)}", parse_as(AdaptationJob))


def policy_info() -> Call[PolicyInfo]:
    return Call("GET", "/v1/policy", parse_as(PolicyInfo))


def adaptation_trigger() -> Call[TriggerState]:
    return Call("GET", "/v1/adaptation-trigger", parse_as(TriggerState))


def list_adapters(site: str | None = None) -> Call[AdapterList]:
    return Call("GET", "/v1/adapters", parse_as(AdapterList), params=query(site=site))


def activate_adapter(adapter_id: str) -> Call[ActivationResponse]:
    path = f"/v1/adapters/{path_segment(adapter_id)}/activate"
    return Call("POST", path, parse_as(ActivationResponse), idempotent=True)


def deactivate_adapter(site: str | None = None) -> Call[ActivationResponse]:
    body = DeactivateSite(site=site)
    return Call(
        "POST",
        "/v1/adapters/deactivate",
        parse_as(ActivationResponse),
        content=json_body(body),
        idempotent=True,
    )


def start_canary(adapter_id: str, rule: CanaryRule | None = None) -> Call[SiteServing]:
    path = f"/v1/adapters/{path_segment(adapter_id)}/canary"
    return Call(
        "POST", path, parse_as(SiteServing), content=json_body(CanaryStart(rule=rule or CanaryRule()))
    )


def decide_canary(site: str, decision: str) -> Call[SiteServing]:
    verb = {"promoted": "promote", "rolled_back": "rollback"}[decision]
    return Call(
        "POST", f"/v1/adapters/sites/{path_segment(site)}/{verb}", parse_as(SiteServing), idempotent=True
    )
