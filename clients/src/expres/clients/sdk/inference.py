"""`ExpresClient` and `AsyncExpresClient`: every public endpoint of the inference service (port 8000),
the one a robot talks to: actions, outcomes, demonstrations, adaptations and adapters."""

from __future__ import annotations

import asyncio
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from typing_extensions import Unpack

from expres.clients.sdk import inference_api, transport
from expres.clients.sdk.errors import WaitTimeout
from expres.clients.sdk.images import Frame, WireFormat
from expres.clients.sdk.inference_api import Array, Demonstration, Vector
from expres.clients.sdk.transport import AsyncClientBase, SyncClientBase
from expres.schemas import defaults
from expres.schemas.common import HealthResponse, ReadinessResponse
from expres.schemas.inference import (
    ActivationResponse,
    ActResponse,
    AdaptationJob,
    AdaptationList,
    AdaptationRequest,
    AdapterList,
    DemonstrationResponse,
    OutcomeResponse,
    PolicyInfo,
    SiteServing,
    TriggerState,
)
from expres.schemas.jobs import FINISHED_JOB_STATES, CanaryRule

if TYPE_CHECKING:  # websockets is imported when a stream is opened, not with the SDK
    from expres.clients.sdk.act_stream import ActStream, AsyncActStream, StreamFormat

INFERENCE_URL = defaults.INFERENCE_URL
DEFAULT_POLL_S = 1.0


def _waited_too_long(job_id: str, timeout_s: float, job: AdaptationJob) -> WaitTimeout:
    progress = f"{job.progress.step}/{job.progress.total}" if job.progress.total else "unknown progress"
    return WaitTimeout(f"adaptation {job_id} still {job.state} ({progress}) after {timeout_s:g} s", last=job)


def _stream_options(
    client: SyncClientBase | AsyncClientBase,
    wire_format: StreamFormat,
    reconnects: int,
    max_message_bytes: int | None,
) -> dict[str, Any]:
    """A client's connection settings, for the act stream it opens."""
    options = client._options
    return {
        "api_key": options.api_key,
        "open_timeout_s": options.timeout.connect,
        "timeout_s": options.timeout.read,
        "headers": options.headers,
        "verify": client._verify,
        "wire_format": wire_format,
        "reconnects": reconnects,
        "max_message_bytes": max_message_bytes,
    }


class ExpresClient(SyncClientBase):
    """Sync client of the inference service. `ExpresClient(base_url, api_key=..., timeout=10.0,
    retries=3, wire_format="png")`; frames given as numpy uint8 (H, W, 3) arrays travel as base64 PNG
    (raw pixels when Pillow is missing or `wire_format="raw"`)."""

    DEFAULT_BASE_URL = INFERENCE_URL

    def __init__(
        self, base_url: str | None = None, *, wire_format: WireFormat = "png", **options: Any
    ) -> None:
        super().__init__(base_url, **options)
        self.wire_format: WireFormat = wire_format

    def act(
        self,
        instruction: str,
        image: Frame,
        *,
        state: Vector | None = None,
        episode_id: str | None = None,
        step_index: int | None = None,
        record: bool = True,
        site: str | None = None,
        steer: bool | None = None,
    ) -> ActResponse:
        """The action chunk for this frame; with `episode_id` and `step_index` the service keeps the
        frame's embedding for the episode's outcome report (`record=False`: nothing kept, the episode
        still keeps its adapter). `site` names the robot's site; None: the memory routes the episode.
        `steer` asks for (True) or against (False) steering by stored successes; None: the service's."""
        call = inference_api.act(
            instruction,
            image,
            state=state,
            episode_id=episode_id,
            step_index=step_index,
            record=record,
            site=site,
            steer=steer,
            wire_format=self.wire_format,
        )
        return self._send(call)

    def act_stream(
        self, *, wire_format: StreamFormat = "raw", reconnects: int = 1, max_message_bytes: int | None = None
    ) -> ActStream:
        """A websocket that carries `act` queries without an HTTP request each (`expres.clients.sdk.act_stream`),
        opened with this client's URL, key, headers, timeouts and TLS settings. `wire_format`: numpy
        frames as raw pixels or PNG files; `reconnects`: how often a broken connection is opened again
        for one query; `max_message_bytes`: the largest reply accepted (None: any)."""
        from expres.clients.sdk.act_stream import ActStream

        return ActStream(self.base_url, **_stream_options(self, wire_format, reconnects, max_message_bytes))

    def act_openvla(
        self, image: np.ndarray, instruction: str, unnorm_key: str | None = None, double_encode: bool = False
    ) -> np.ndarray:
        """OpenVLA `deploy.py` contract: one 7-D action (float32)."""
        return self._send(inference_api.act_openvla(image, instruction, unnorm_key, double_encode))

    def report_outcome(
        self, episode_id: str, *, success: bool, executed_actions: Array, task: str, domain: str | None = None
    ) -> OutcomeResponse:
        """How the episode ended and every action executed (T x 7); never retried (409 on a repeat)."""
        call = inference_api.report_outcome(
            episode_id, success=success, executed_actions=executed_actions, task=task, domain=domain
        )
        return self._send(call)

    def post_demonstration(self, **demo: Unpack[Demonstration]) -> DemonstrationResponse:
        """An expert demonstration: `instruction`, `task`, `frames`, `actions` (T x 7), optional
        `step_indices` (default 0, 1, ...), `states`, `domain`, `episode_id`; never retried."""
        return self._send(inference_api.post_demonstration(demo, self.wire_format))

    def create_adaptation(self, request: AdaptationRequest | None = None, **fields: Any) -> AdaptationJob:
        """Queues an adaptation (202); `method`, `preset`, `overrides`, `episode_ids`, `activate`, `exclusive`."""
        return self._send(inference_api.create_adaptation(request, **fields))

    def get_adaptation(self, job_id: str) -> AdaptationJob:
        return self._send(inference_api.get_adaptation(job_id))

    def list_adaptations(self, limit: int | None = None, site: str | None = None) -> AdaptationList:
        """Newest first; `site`: only that site's (a key bound to a site sees its own only)."""
        return self._send(inference_api.list_adaptations(limit, site))

    def wait_for_adaptation(
        self, job_id: str, timeout: float = 600.0, poll_s: float = DEFAULT_POLL_S
    ) -> AdaptationJob:
        """Polls until the job is succeeded, failed or cancelled and returns it (check `state`);
        WaitTimeout (with the last state) when `timeout` seconds pass first."""
        deadline = time.monotonic() + timeout
        while True:
            job = self.get_adaptation(job_id)
            if job.state in FINISHED_JOB_STATES:
                return job
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise _waited_too_long(job_id, timeout, job)
            time.sleep(min(poll_s, remaining))

    def cancel_adaptation(self, job_id: str) -> AdaptationJob:
        return self._send(inference_api.cancel_adaptation(job_id))

    def adaptation_trigger(self) -> TriggerState:
        return self._send(inference_api.adaptation_trigger())

    def list_adapters(self, site: str | None = None) -> AdapterList:
        return self._send(inference_api.list_adapters(site))

    def activate_adapter(self, adapter_id: str) -> ActivationResponse:
        return self._send(inference_api.activate_adapter(adapter_id))

    def deactivate_adapter(self, site: str | None = None) -> ActivationResponse:
        """`site` back to the base model; None: every site."""
        return self._send(inference_api.deactivate_adapter(site))

    def start_canary(self, adapter_id: str, rule: CanaryRule | None = None) -> SiteServing:
        return self._send(inference_api.start_canary(adapter_id, rule))

    def promote_canary(self, site: str) -> SiteServing:
        return self._send(inference_api.decide_canary(site, "promoted"))

    def rollback_canary(self, site: str) -> SiteServing:
        return self._send(inference_api.decide_canary(site, "rolled_back"))

    def policy_info(self) -> PolicyInfo:
        """What the serving policy takes (frame size, state size) and gives (chunk size, steps to run)."""
        return self._send(inference_api.policy_info())

    def healthz(self) -> HealthResponse:
        return self._send(transport.healthz())

    def readyz(self) -> ReadinessResponse:
        return self._send(transport.readyz())


class AsyncExpresClient(AsyncClientBase):
    """Async mirror of `ExpresClient`: the same methods, awaited."""

    DEFAULT_BASE_URL = INFERENCE_URL

    def __init__(
        self, base_url: str | None = None, *, wire_format: WireFormat = "png", **options: Any
    ) -> None:
        super().__init__(base_url, **options)
        self.wire_format: WireFormat = wire_format

    async def act(
        self,
        instruction: str,
        image: Frame,
        *,
        state: Vector | None = None,
        episode_id: str | None = None,
        step_index: int | None = None,
        record: bool = True,
        site: str | None = None,
        steer: bool | None = None,
    ) -> ActResponse:
        call = inference_api.act(
            instruction,
            image,
            state=state,
            episode_id=episode_id,
            step_index=step_index,
            record=record,
            site=site,
            steer=steer,
            wire_format=self.wire_format,
        )
        return await self._send(call)

    async def act_stream(
        self, *, wire_format: StreamFormat = "raw", reconnects: int = 1, max_message_bytes: int | None = None
    ) -> AsyncActStream:
        """`ExpresClient.act_stream`, open; close it with `aclose()` or use it in `async with`."""
        from expres.clients.sdk.act_stream import AsyncActStream

        stream = AsyncActStream(
            self.base_url, **_stream_options(self, wire_format, reconnects, max_message_bytes)
        )
        return await stream.open()

    async def act_openvla(
        self, image: np.ndarray, instruction: str, unnorm_key: str | None = None, double_encode: bool = False
    ) -> np.ndarray:
        return await self._send(inference_api.act_openvla(image, instruction, unnorm_key, double_encode))

    async def report_outcome(
        self, episode_id: str, *, success: bool, executed_actions: Array, task: str, domain: str | None = None
    ) -> OutcomeResponse:
        call = inference_api.report_outcome(
            episode_id, success=success, executed_actions=executed_actions, task=task, domain=domain
        )
        return await self._send(call)

    async def post_demonstration(self, **demo: Unpack[Demonstration]) -> DemonstrationResponse:
        return await self._send(inference_api.post_demonstration(demo, self.wire_format))

    async def create_adaptation(
        self, request: AdaptationRequest | None = None, **fields: Any
    ) -> AdaptationJob:
        return await self._send(inference_api.create_adaptation(request, **fields))

    async def get_adaptation(self, job_id: str) -> AdaptationJob:
        return await self._send(inference_api.get_adaptation(job_id))

    async def list_adaptations(self, limit: int | None = None, site: str | None = None) -> AdaptationList:
        """Newest first; `site`: only that site's (a key bound to a site sees its own only)."""
        return await self._send(inference_api.list_adaptations(limit, site))

    async def wait_for_adaptation(
        self, job_id: str, timeout: float = 600.0, poll_s: float = DEFAULT_POLL_S
    ) -> AdaptationJob:
        deadline = time.monotonic() + timeout
        while True:
            job = await self.get_adaptation(job_id)
            if job.state in FINISHED_JOB_STATES:
                return job
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise _waited_too_long(job_id, timeout, job)
            await asyncio.sleep(min(poll_s, remaining))

    async def cancel_adaptation(self, job_id: str) -> AdaptationJob:
        return await self._send(inference_api.cancel_adaptation(job_id))

    async def adaptation_trigger(self) -> TriggerState:
        return await self._send(inference_api.adaptation_trigger())

    async def list_adapters(self, site: str | None = None) -> AdapterList:
        return await self._send(inference_api.list_adapters(site))

    async def activate_adapter(self, adapter_id: str) -> ActivationResponse:
        return await self._send(inference_api.activate_adapter(adapter_id))

    async def deactivate_adapter(self, site: str | None = None) -> ActivationResponse:
        return await self._send(inference_api.deactivate_adapter(site))

    async def start_canary(self, adapter_id: str, rule: CanaryRule | None = None) -> SiteServing:
        return await self._send(inference_api.start_canary(adapter_id, rule))

    async def promote_canary(self, site: str) -> SiteServing:
        return await self._send(inference_api.decide_canary(site, "promoted"))

    async def rollback_canary(self, site: str) -> SiteServing:
        return await self._send(inference_api.decide_canary(site, "rolled_back"))

    async def policy_info(self) -> PolicyInfo:
        return await self._send(inference_api.policy_info())

    async def healthz(self) -> HealthResponse:
        return await self._send(transport.healthz())

    async def readyz(self) -> ReadinessResponse:
        return await self._send(transport.readyz())
