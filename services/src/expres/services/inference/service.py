"""The inference service's core, free of HTTP: act, record outcomes and demonstrations, queue and
follow adaptations. Errors are `expres.services.common` exceptions, which the app turns into HTTP answers."""

from __future__ import annotations

import asyncio
import collections
import logging
import time
import uuid
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import numpy as np
from starlette.concurrency import run_in_threadpool

from expres.clients.sdk.images import encoder_frame
from expres.schemas.defaults import DEFAULT_SITE
from expres.schemas.inference import (
    ActQuery,
    ActResponse,
    AdaptationJob,
    AdaptationList,
    AdaptationProgress,
    AdaptationRequest,
    DemonstrationRequest,
    DemonstrationResponse,
    ImageField,
    OutcomeRequest,
    OutcomeResponse,
    PolicyInfo,
    StageTimings,
)
from expres.schemas.jobs import FINISHED_JOB_STATES, AdaptationSpec, CanaryOutcome, Job, JobCreate
from expres.schemas.memory import ExperienceIn, RetrieveRequest, Source
from expres.services.common.exceptions import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    ServiceError,
)
from expres.services.inference.adapter_swap import AdapterManager
from expres.services.inference.config import InferenceSettings
from expres.services.inference.engine import ActItem, PolicyEngine
from expres.services.inference.episode_cache import CachedStep, EpisodeCache, episode_in_use
from expres.services.inference.images import FrameBytes, decode_image, resize
from expres.services.inference.labels import chunk_label
from expres.services.inference.memory_link import MemoryLink
from expres.services.inference.routing import (
    FALLBACK,
    EpisodeRoute,
    EpisodeRoutes,
    RouteChoice,
    explicit,
    vote,
)
from expres.services.inference.steering import UNSTEERED, Steerer, Steering
from expres.services.inference.trigger import AdaptationTrigger
from expres.services.policy.job_config import job_config

logger = logging.getLogger("expres.inference")
# Payloads up to this many base64 characters (a 256x256 frame even as raw pixels or noisy PNG) are
# decoded on the event loop; larger ones, whose decoding can take long, in the thread pool.
INLINE_DECODE_CHARS = 300_000


class InferenceService:
    def __init__(
        self,
        settings: InferenceSettings,
        engine: PolicyEngine,
        memory: MemoryLink,
        episodes: EpisodeCache,
        trigger: AdaptationTrigger,
        adapters: AdapterManager,
    ) -> None:
        self.settings = settings
        self.engine = engine
        self.memory = memory
        self.episodes = episodes
        self.trigger = trigger
        self.adapters = adapters
        self._tokens: dict[str, list[int]] = {}
        self.routes = EpisodeRoutes(settings.routed_episodes, settings.episode_ttl_s)
        self.steerer = Steerer(settings, memory, engine.policy.encoder_id)
        self.steer_counts: collections.Counter[str] = collections.Counter()  # queries, by steered or not
        self.route_counts: collections.Counter[str] = collections.Counter()  # new routes, by how
        # One adaptation decision at a time, and none between an outcome being counted and that
        # outcome's own decision: otherwise the background retry can queue the job the outcome
        # triggered, and the outcome's response would not name it.
        self._adapt_lock = asyncio.Lock()

    # --- acting ----------------------------------------------------------------------------------------
    async def act(
        self, request: ActQuery, image: ImageField | FrameBytes, bound_site: str | None = None
    ) -> ActResponse:
        """`image`: the query's frame (an `ActRequest`'s `image`, or a stream message's bytes).
        `bound_site`: the site of a site-bound caller (the request's `site` is already it); such a
        caller cannot join an episode another robot started (409)."""
        started = time.perf_counter()
        instruction = _instruction(request.instruction, "instruction")
        state = self._state(request.state, "state")
        episode_id = request.episode_id
        if episode_id is not None and request.record:
            self.episodes.check_open(episode_id)
        route = None if episode_id is None else self.routes.get(episode_id)
        if bound_site is not None and episode_id is not None:
            elsewhere = route is not None and route.choice.site != bound_site
            if elsewhere or self.episodes.owned_elsewhere(episode_id, bound_site):
                raise episode_in_use(episode_id)
        if route is not None and request.site is not None and route.choice.site != request.site:
            route = None  # the robot says it moved: choose again
        steering: Steering | None = None
        recorded = episode_id is not None and request.record and request.step_index is not None
        keep_frame = recorded and self.settings.keep_frames == "all"
        if (
            route is not None
            and self.steerer.mode(request.steer, route.choice.site, route.adapter_id is not None) == "off"
        ):
            # The common case: the batcher expects this request while its frame decodes.
            with self.engine.expect() as ticket:
                pixels = await self._decode(image, "image")
                decoded = routed = steered = time.perf_counter()
                result, info, route = await self._act_routed(
                    pixels, instruction, state, route, None, ticket, keep_frame=keep_frame
                )
        else:
            pixels = await self._decode(image, "image")
            decoded = time.perf_counter()
            embedding = None
            if route is None:
                route, embedding = await self._route(request.site, episode_id, pixels, request.steer)
            routed = time.perf_counter()
            embedding, steering = await self._steer(request.steer, route, pixels, instruction, embedding)
            steered = time.perf_counter()
            with self.engine.expect() as ticket:
                result, info, route = await self._act_routed(
                    pixels, instruction, state, route, embedding, ticket, steering, keep_frame
                )
        if episode_id is not None:
            self.routes.put(episode_id, route)
            if recorded:
                assert request.step_index is not None  # `recorded` says so
                self.episodes.add(
                    episode_id,
                    CachedStep(request.step_index, result.embedding, instruction, state, result.frame),
                    owner=bound_site,
                )
        finished = time.perf_counter()
        return ActResponse(
            actions=result.chunk.tolist(),
            chunk_size=int(result.chunk.shape[0]),
            execute_steps=self.engine.execute_steps,
            adapter_id=result.adapter_id,
            checkpoint_id=self.engine.policy.checkpoint_id,
            episode_id=episode_id,
            step_index=request.step_index,
            route=route.info(),
            steering=None if steering is None else steering.info,
            batch_size=info.size,
            timing=StageTimings(
                decode_ms=(decoded - started) * 1000,
                route_ms=(routed - decoded) * 1000,
                steer_ms=0.0 if steering is None else (steered - routed) * 1000,
                queue_ms=info.queue_s * 1000,
                infer_ms=info.run_s * 1000,
                total_ms=(finished - started) * 1000,
            ),
        )

    async def act_pixels(self, pixels: np.ndarray, instruction: str, site: str | None = None) -> np.ndarray:
        """The OpenVLA route: an already decoded frame -> the chunk (routed on the frame without `site`)."""
        instruction = _instruction(instruction, "instruction")
        frame = await run_in_threadpool(resize, pixels, self.settings.image_size)
        route, embedding = await self._route(site, None, frame, None)
        embedding, steering = await self._steer(None, route, frame, instruction, embedding)
        with self.engine.expect() as ticket:
            result, _, _ = await self._act_routed(
                frame, instruction, None, route, embedding, ticket, steering
            )
        return result.chunk

    # --- steering ----------------------------------------------------------------------------------
    async def _steer(
        self,
        requested: bool | None,
        route: EpisodeRoute,
        pixels: np.ndarray,
        instruction: str,
        embedding: np.ndarray | None,
    ) -> tuple[np.ndarray | None, Steering | None]:
        """The neighbours that steer this query (None: not steered) and the frame's embedding, which
        steering needs first and the forward pass then reuses."""
        mode = self.steerer.mode(requested, route.choice.site, route.adapter_id is not None)
        if mode == "off":
            return embedding, None
        if route.choice.site is None:  # no site known (fallback): no site's successes to steer with
            self.steer_counts["unsteered"] += 1
            return embedding, UNSTEERED
        if embedding is None:
            embedding = (await self.engine.embed(pixels[None]))[0]
        steering = await self.steerer.neighbours(embedding, instruction, route.choice.site)
        self.steer_counts["steered" if steering.prior is not None else "unsteered"] += 1
        return embedding, steering

    # --- routing ---------------------------------------------------------------------------------------
    async def _route(
        self, site: str | None, episode_id: str | None, pixels: np.ndarray, steer: bool | None
    ) -> tuple[EpisodeRoute, np.ndarray | None]:
        """The route of a new episode (or of a one-off query): the named site, else the memory's vote on
        the frame's embedding (returned, so the frame is not embedded twice). Steering needs the site
        (its successes steer) even where no site has an adapter."""
        embedding = None
        may_steer = steer is True or (steer is None and self.settings.steering != "off")
        if site is not None:
            choice = explicit(site)
        elif not self.settings.routing:
            choice = RouteChoice(self.settings.default_domain, "explicit")
        elif not self.adapters.any_serving and not may_steer:
            choice = FALLBACK  # no site has an adapter: the base would serve whatever the vote
        else:
            embedding = (await self.engine.embed(pixels[None]))[0]
            choice = await self._vote(embedding)
        adapter_id, arm = (
            (None, None) if choice.site is None else self.adapters.serving(choice.site, episode_id)
        )
        self.route_counts[choice.how] += 1
        return EpisodeRoute(choice, adapter_id, arm), embedding

    async def _vote(self, embedding: np.ndarray) -> RouteChoice:
        settings = self.settings
        request = RetrieveRequest(
            queries=[embedding.tolist()], encoder_id=self.engine.policy.encoder_id, k=settings.routing_k
        )
        try:
            answer = await self.memory.call("route by the memory", self.memory.client.retrieve(request))
        except ServiceError as exc:
            logger.warning("routing without the memory: the base serves this episode (%s)", exc.detail)
            return FALLBACK
        (result,) = answer.results
        hits = [
            (hit.domain, hit.similarity)
            for buffer in (result.success, result.failure)
            if buffer is not None
            for hit in buffer.hits
        ]
        return vote(hits, settings.routing_k, settings.routing_min_similarity)

    async def _act_routed(
        self,
        pixels: np.ndarray,
        instruction: str,
        state: np.ndarray | None,
        route: EpisodeRoute,
        embedding: np.ndarray | None,
        ticket: object,
        steering: Steering | None = None,
        keep_frame: bool = False,
    ) -> tuple[Any, Any, EpisodeRoute]:
        prior = None if steering is None else steering.prior
        async with self.adapters.using(route.adapter_id) as served:
            item = ActItem(pixels, instruction, state, served, embedding, prior, keep_frame)
            result, info = await self.engine.act(item, ticket)  # type: ignore[arg-type]
        if served != route.adapter_id:  # its adapter could not be loaded: the base, said as such
            route = EpisodeRoute(RouteChoice(route.choice.site, "fallback"), None, None)
        return result, info, route

    # --- outcomes and demonstrations -------------------------------------------------------------------
    async def outcome(
        self, episode_id: str, request: OutcomeRequest, bound_site: str | None = None
    ) -> OutcomeResponse:
        """`bound_site`: the site of a site-bound caller (the route has put it in `domain`), whose
        outcome is for an episode it started (another robot's is as unknown, 404)."""
        steps = self.episodes.begin_outcome(episode_id, owner=bound_site)
        try:
            actions = np.asarray(request.executed_actions, dtype=np.float32)
            stored = [step for step in steps if step.step_index < len(actions)]
            skipped = [step.step_index for step in steps if step.step_index >= len(actions)]
            if not stored:
                raise InvalidInputError(
                    "executed_actions",
                    f"{len(actions)} actions, but the episode's first query was at step {steps[0].step_index}: "
                    "no query step can be labelled",
                )
            items = [
                await self._experience(
                    step.embedding,
                    step.instruction,
                    step.state,
                    actions,
                    step.step_index,
                    request.task,
                    request.domain,
                    episode_id,
                    request.success,
                    "policy",
                    step.frame,
                )
                for step in stored
            ]
            answer = await self.memory.call(
                "store the episode's experiences",
                self.memory.client.insert_experiences(items, new_episodes=True),
            )
        except BaseException:
            self.episodes.abort_outcome(episode_id)
            raise
        self.episodes.finish_outcome(episode_id)
        self.steerer.record_outcome(request.domain or self.settings.default_domain, request.success)
        await self._count_for_canary(episode_id, request.success)
        job_id = await self._record_then_adapt(
            partial(self.trigger.record_outcome, request.success, len(answer.ids))
        )
        return OutcomeResponse(
            episode_id=episode_id,
            buffer="success" if request.success else "failure",
            experience_ids=answer.ids,
            skipped_steps=skipped,
            adaptation_job_id=job_id,
            trigger=self.trigger.state(),
        )

    async def _count_for_canary(self, episode_id: str, success: bool) -> None:
        """An episode served on a canary's arm counts for it; the outcome itself is stored already, so a
        memory that cannot take the count is logged, never an error."""
        route = self.routes.pop(episode_id)
        if route is None or route.arm is None or route.choice.site is None:
            return
        outcome = CanaryOutcome(
            site=route.choice.site, episode_id=episode_id, adapter_id=route.adapter_id, success=success
        )
        try:
            site = await self.memory.call(
                "count the outcome for the canary", self.memory.client.record_canary_outcome(outcome)
            )
            if site.canary is None:  # this outcome decided it: serve the decision from the next episode
                await self.adapters.follow_registry()
        except ServiceError as exc:
            logger.warning("canary outcome of %s not counted: %s", episode_id, exc.detail)

    def policy_info(self) -> PolicyInfo:
        policy = self.engine.policy
        return PolicyInfo(
            checkpoint_id=policy.checkpoint_id,
            encoder_id=policy.encoder_id,
            image_size=self.settings.image_size,
            state_dim=policy.state_dim,
            action_dim=policy.action_dim,
            chunk_size=policy.chunk_size,
            execute_steps=policy.execute_steps,
        )

    async def demonstration(self, request: DemonstrationRequest) -> DemonstrationResponse:
        instruction = _instruction(request.instruction, "instruction")
        episode_id = request.episode_id or f"demo-{uuid.uuid4().hex}"
        if request.episode_id is not None:
            # Refused before its frames are embedded: an import that resumes re-sends episodes it stored.
            stored = await self.memory.call(
                "look the episode up",
                self.memory.client.list_experiences(episode_id=episode_id, limit=1),
            )
            if stored.items:
                raise ConflictError(
                    f"episode {episode_id!r} is already stored; an episode is written once, use a new "
                    "episode id"
                )
        states = (
            [self._state(s, f"states.{i}") for i, s in enumerate(request.states)] if request.states else None
        )
        frames = np.stack(
            [await self._decode(frame, f"frames.{i}") for i, frame in enumerate(request.frames)]
        )
        embeddings = await self.engine.embed(frames)
        kept = await self.engine.encoder_frames(frames) if self.settings.keep_frames != "none" else None
        actions = np.asarray(request.actions, dtype=np.float32)
        steps = request.step_indices or list(range(len(frames)))
        items = [
            await self._experience(
                embeddings[i],
                instruction,
                None if states is None else states[i],
                actions,
                step,
                request.task,
                request.domain,
                episode_id,
                True,
                "demonstration",
                None if kept is None else kept[i],
            )
            for i, step in enumerate(steps)
        ]
        answer = await self.memory.call(
            "store the demonstration", self.memory.client.insert_experiences(items, new_episodes=True)
        )
        job_id = await self._record_then_adapt(partial(self.trigger.record_experiences, len(answer.ids)))
        return DemonstrationResponse(
            episode_id=episode_id, experience_ids=answer.ids, adaptation_job_id=job_id
        )

    # --- adaptations -----------------------------------------------------------------------------------
    async def maybe_adapt(self) -> str | None:
        """Queue an automatic adaptation when the trigger says so; never fails the calling request
        (its data is stored already): a refusal or an unreachable queue is logged and retried later."""
        async with self._adapt_lock:
            return await self._maybe_adapt_locked()

    async def _record_then_adapt(self, record: Callable[[], None]) -> str | None:
        """Counts new data in the trigger (a state-file write, so off the loop), then decides."""
        async with self._adapt_lock:
            await run_in_threadpool(record)
            return await self._maybe_adapt_locked()

    async def _maybe_adapt_locked(self) -> str | None:
        if not self.trigger.should_adapt():
            return None
        spec = AdaptationSpec(
            method=self.settings.auto_adapt_method, overrides=self.settings.auto_adapt_overrides
        )
        try:
            job = await self.memory.call(
                "queue an adaptation", self.memory.client.create_job(JobCreate(spec=spec, exclusive=True))
            )
        except ServiceError as exc:
            logger.warning("automatic adaptation not queued: %s", exc.detail)
            return None
        await run_in_threadpool(self.trigger.job_queued, job.id)
        logger.info(
            "automatic adaptation queued",
            extra={"job_id": job.id, "trigger": self.trigger.state().model_dump()},
        )
        return job.id

    async def create_adaptation(self, request: AdaptationRequest) -> AdaptationJob:
        spec = AdaptationSpec(
            method=request.method,
            preset=request.preset,
            overrides=request.overrides,
            episode_ids=request.episode_ids,
            base_checkpoint_id=self.engine.policy.checkpoint_id,
            activate=request.activate,
            site=request.site,
        )
        try:
            job_config(spec, policy_defaults=self.engine.policy.adaptation_defaults)
        except ValueError as exc:
            raise InvalidInputError("overrides", str(exc)) from exc
        job = await self.memory.call(
            "queue the adaptation",
            self.memory.client.create_job(JobCreate(spec=spec, exclusive=request.exclusive)),
        )
        await run_in_threadpool(self.trigger.job_queued, job.id)
        return adaptation_view(job)

    async def adaptation(self, job_id: str) -> AdaptationJob:
        return adaptation_view(
            await self.memory.call(f"read job {job_id}", self.memory.client.get_job(job_id))
        )

    async def cancel_adaptation(self, job_id: str) -> AdaptationJob:
        job = await self.memory.call(f"read job {job_id}", self.memory.client.get_job(job_id))
        if job.state in FINISHED_JOB_STATES:
            raise ConflictError(f"job {job_id} already finished ({job.state}); nothing to cancel")
        return adaptation_view(
            await self.memory.call(f"cancel job {job_id}", self.memory.client.cancel_job(job_id))
        )

    async def adaptations(self, limit: int, site: str | None = None) -> AdaptationList:
        page = await self.memory.call("list jobs", self.memory.client.list_jobs(limit=limit, site=site))
        return AdaptationList(items=[adaptation_view(job) for job in page.items])

    async def follow_pending_job(self) -> None:
        job_id = self.trigger.pending_job_id
        if job_id is None:
            return
        try:
            job = await self.memory.call(f"read job {job_id}", self.memory.client.get_job(job_id))
        except NotFoundError:
            # A restored pending job the memory service no longer knows (its data was reset): waiting
            # for it would switch the trigger off for good.
            await run_in_threadpool(self.trigger.job_finished, job_id)
            return
        if job.state in FINISHED_JOB_STATES:
            await run_in_threadpool(self.trigger.job_finished, job_id)

    # --- helpers ---------------------------------------------------------------------------------------
    async def _decode(self, image: ImageField | FrameBytes, field: str) -> np.ndarray:
        settings = self.settings
        length = (
            image.size
            if isinstance(image, FrameBytes)
            else len(image if isinstance(image, str) else image.data)
        )
        if length <= INLINE_DECODE_CHARS:
            # A camera frame decodes in about a millisecond: cheaper here than a hop to a worker thread.
            return decode_image(image, field, settings.max_image_pixels, settings.image_size)
        return await run_in_threadpool(
            decode_image, image, field, settings.max_image_pixels, settings.image_size
        )

    def _state(self, state: Sequence[float] | None, field: str) -> np.ndarray | None:
        if state is None:
            return None
        expected = self.engine.state_dim
        if expected and len(state) != expected:
            raise InvalidInputError(
                field, f"expected {expected} values (the policy's proprio state), got {len(state)}"
            )
        with np.errstate(over="ignore"):
            values = np.asarray(state, dtype=np.float32)
        if not np.all(np.isfinite(values)):  # finite as JSON numbers, beyond float32 (~3.4e38) here
            raise InvalidInputError(field, "values must fit a 32-bit float (|x| < 3.4e38)")
        return values

    async def _experience(
        self,
        embedding: np.ndarray,
        instruction: str,
        state: np.ndarray | None,
        actions: np.ndarray,
        step_index: int,
        task: str,
        domain: str | None,
        episode_id: str,
        success: bool,
        source: Source,
        frame: np.ndarray | None = None,
    ) -> ExperienceIn:
        tokens = self._tokens.get(instruction)
        if tokens is None:
            tokens = self._tokens[instruction] = await self.engine.tokenize(instruction)
        policy = self.engine.policy
        return ExperienceIn(
            embedding=embedding.tolist(),
            encoder_id=policy.encoder_id,
            instruction=instruction,
            instruction_tokens=tokens,
            task=task,
            domain=domain or self.settings.default_domain,
            episode_id=episode_id,
            step_index=step_index,
            action_chunk=chunk_label(actions, step_index, policy.chunk_size).tolist(),
            state=None if state is None else state.tolist(),
            success=success,
            source=source,
            frame=None if frame is None else encoder_frame(frame),
        )


def adaptation_view(job: Job) -> AdaptationJob:
    progress = job.progress
    result = job.result or {}
    gate = result.get("gate", job.metrics.get("gate"))
    return AdaptationJob(
        id=job.id,
        state=job.state,
        site=job.spec.site or DEFAULT_SITE,  # where the trainer takes a job that names none
        method=job.spec.method,
        preset=job.spec.preset,
        overrides=job.spec.overrides,
        episode_ids=job.spec.episode_ids,
        activate=job.spec.activate,
        progress=AdaptationProgress(
            step=progress.step,
            total=progress.total,
            fraction=progress.step / progress.total if progress.total else None,
            message=progress.message,
        ),
        metrics=job.metrics,
        adapter_id=result.get("adapter_id"),
        gate=gate if isinstance(gate, dict) else None,
        error=job.error,
        attempts=job.attempts,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
    )


def _instruction(instruction: str, field: str) -> str:
    if not isinstance(instruction, str) or not instruction.strip():
        raise InvalidInputError(field, "expected a non-empty instruction")
    return instruction
