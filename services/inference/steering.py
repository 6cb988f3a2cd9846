"""Which stored successes steer a query: the site's nearest successes of the same command.

The policy side (how a prior tilts the bins) lives in `expres.services.policy.steering`; this module
decides whether a query is steered (the service's mode, its sites, the request's `steer`), asks the
memory for the neighbours and turns them into a `SteeringPrior`. The memory being down or slow, or
nothing similar enough, leaves the query unsteered: steering never fails a request, never delays one by
more than `EXPRES_STEERING_TIMEOUT_S`, and after a failure stops asking for `EXPRES_MEMORY_RETRY_AFTER_S`
(a robot queries several times a second; routing asks once per episode, steering at every query).
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass

import numpy as np

from expres.schemas.inference import SteeringInfo, SteeringNeighbour
from expres.schemas.memory import RetrievalFilters, RetrieveRequest
from expres.services.common.exceptions import ServiceError
from expres.services.inference.config import InferenceSettings
from expres.services.inference.memory_link import MemoryLink
from expres.services.policy.steering import SteeringPrior

logger = logging.getLogger("expres.inference")


@dataclass(frozen=True)
class Steering:
    prior: SteeringPrior | None  # None: nothing steers this row
    info: SteeringInfo


class Steerer:
    def __init__(self, settings: InferenceSettings, memory: MemoryLink, encoder_id: str) -> None:
        self.settings = settings
        self.memory = memory
        self.encoder_id = encoder_id
        self._quiet_until = 0.0  # monotonic time before which the memory is not asked again

    def mode(self, requested: bool | None, site: str | None) -> str:
        """`on`, `auto` or `off` for a query of `site` (None: served by fallback) that asked `requested`."""
        if requested is False:
            return "off"
        configured = self.settings.steering
        if requested is True:
            return configured if configured != "off" else "on"
        sites = self.settings.steering_sites
        if configured == "off" or (sites and site not in sites):
            return "off"
        return configured

    async def neighbours(
        self, embedding: np.ndarray, instruction: str, site: str | None, mode: str
    ) -> Steering:
        settings = self.settings
        request = RetrieveRequest(
            queries=[embedding.tolist()],
            encoder_id=self.encoder_id,
            k=settings.steering_k,
            buffers=["success"],
            filters=RetrievalFilters(instruction=instruction, domain=site),
            include_records=True,
            include_embeddings=False,
        )
        if time.monotonic() < self._quiet_until:
            return UNSTEERED
        try:
            answer = await asyncio.wait_for(
                self.memory.call("steer by the memory", self.memory.client.retrieve(request)),
                settings.steering_timeout_s,
            )
        except (ServiceError, TimeoutError) as exc:
            self._quiet_until = time.monotonic() + settings.memory_retry_after_s
            detail = getattr(exc, "detail", None) or f"no answer within {settings.steering_timeout_s:g} s"
            logger.warning(
                "steering without the memory for %d s: chunks are not steered (%s)",
                settings.memory_retry_after_s,
                detail,
            )
            return UNSTEERED
        (result,) = answer.results
        hits = [
            hit
            for hit in (result.success.hits if result.success is not None else [])
            if hit.similarity >= settings.steering_min_similarity and hit.record is not None
        ]
        if not hits:
            return UNSTEERED
        weight = settings.steering_weight
        if mode == "auto":
            weight *= len(hits) / settings.steering_k
        chunks = _same_horizon(
            [np.asarray(hit.record.action_chunk, np.float32) for hit in hits if hit.record]
        )
        prior = SteeringPrior(chunks, weight, settings.steering_sigma_bins, settings.steering_agreement)
        neighbours = [
            SteeringNeighbour(id=hit.id, similarity=hit.similarity, episode_id=hit.episode_id) for hit in hits
        ]
        return Steering(prior, SteeringInfo(weight=weight, neighbours=neighbours))


UNSTEERED = Steering(None, SteeringInfo(weight=0.0, neighbours=[]))


def _same_horizon(chunks: list[np.ndarray]) -> np.ndarray:
    """Stacks chunks of possibly different lengths, each padded with its last action to the longest."""
    horizon = max(chunk.shape[0] for chunk in chunks)
    rows = [chunk[np.minimum(np.arange(horizon), chunk.shape[0] - 1)] for chunk in chunks]
    return np.stack(rows)
