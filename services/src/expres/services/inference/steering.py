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
import collections
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from expres.schemas.inference import SteeringInfo, SteeringNeighbour
from expres.schemas.memory import RetrievalFilters, RetrieveRequest
from expres.services.common.exceptions import ServiceError
from expres.services.inference.config import InferenceSettings
from expres.services.inference.memory_link import MemoryLink
from expres.services.policy.steering import SteeringPrior, fit_horizon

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
        self._outcomes: dict[str, collections.deque[bool]] = {}  # per site, the last outcomes
        self._lock = threading.Lock()

    def record_outcome(self, site: str, success: bool) -> None:
        """An outcome reported at `site`: what `auto` decides by."""
        with self._lock:
            window = self._outcomes.setdefault(site, collections.deque(maxlen=self.settings.steering_window))
            window.append(bool(success))

    def site_success(self, site: str) -> tuple[int, int]:
        """(successes, outcomes) in the site's window."""
        with self._lock:
            window = self._outcomes.get(site, ())
            return sum(window), len(window)

    def failing(self, site: str | None) -> bool:
        """`auto`'s rule: the site's last `steering_window` outcomes (a full window) succeeded less often
        than `steering_threshold` (the paper's theta_adapt, 0.8, by default)."""
        if site is None:
            return False
        successes, count = self.site_success(site)
        settings = self.settings
        return count >= settings.steering_window and successes < settings.steering_threshold * count

    def mode(self, requested: bool | None, site: str | None, adapted: bool = False) -> str:
        """`on` or `off` for a query of `site` (None: served by fallback) that asked `requested` and is
        served by the site's adapter (`adapted`) or the base: the request's word first, then the
        service's mode and its sites. `auto` steers only what the base serves, at a site whose recent
        outcomes are failing: steering lifts the base, and an adapter fitted to the site's
        demonstrations lost success to it on both seed plans (docs/adaptation.md)."""
        if requested is not None:
            return "on" if requested else "off"
        configured = self.settings.steering
        sites = self.settings.steering_sites
        if configured == "off" or (sites and site not in sites):
            return "off"
        if configured == "auto" and (adapted or not self.failing(site)):
            return "off"
        return "on"

    async def neighbours(self, embedding: np.ndarray, instruction: str, site: str | None) -> Steering:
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
        labels = [np.asarray(hit.record.action_chunk, np.float32) for hit in hits if hit.record]
        horizon = max(len(label) for label in labels)  # each padded with its last action to the longest
        chunks = np.concatenate([fit_horizon(label[None], horizon) for label in labels])
        prior = SteeringPrior(chunks, weight, settings.steering_sigma_bins, settings.steering_agreement)
        neighbours = [
            SteeringNeighbour(id=hit.id, similarity=hit.similarity, episode_id=hit.episode_id) for hit in hits
        ]
        return Steering(prior, SteeringInfo(weight=weight, neighbours=neighbours))


UNSTEERED = Steering(None, SteeringInfo(weight=0.0, neighbours=[]))
