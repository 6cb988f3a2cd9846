"""The inference service app: `create_app(settings)`; the policy loads in `lifespan`, never at import."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Callable, Iterator, Mapping
from contextlib import asynccontextmanager

from fastapi import FastAPI
from prometheus_client import Gauge
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from starlette.concurrency import run_in_threadpool

from expres.clients.sdk import AsyncMemoryClient, RetryPolicy
from expres.schemas.auth import Principal
from expres.services.common.app import DEGRADED, create_service_app
from expres.services.common.auth import relay_headers
from expres.services.common.exceptions import ServiceError
from expres.services.common.key_directory import Introspect, memory_key_resolver
from expres.services.common.logs import current_request_id
from expres.services.inference.adapter_swap import AdapterManager
from expres.services.inference.api.routes import act, act_stream, adaptations, adapters, episodes
from expres.services.inference.config import InferenceSettings
from expres.services.inference.engine import PolicyEngine
from expres.services.inference.episode_cache import EpisodeCache
from expres.services.inference.memory_link import MemoryLink
from expres.services.inference.service import InferenceService
from expres.services.inference.trigger import AdaptationTrigger
from expres.services.policy.protocol import Policy

SERVICE = "inference"
VERSION = "0.1.0"
logger = logging.getLogger("expres.inference")

DESCRIPTION = """
Serves action chunks of the embedded VLA (or its active LoRA adapter) with dynamic batching, keeps the
frame embeddings of running episodes, turns episode outcomes and demonstrations into experiences in the
memory service, queues adaptations (automatically when the rolling success rate drops below
theta_adapt, paper 4.5) and hot-swaps the adapters trainer workers publish. `POST /act` speaks OpenVLA's
deploy.py contract. While the memory service is down `/v1/act` keeps serving and writes answer 503.
"""

# The serving path fails fast while memory is down (one quick retry), rather than holding a request.
MEMORY_RETRY = RetryPolicy(max_retries=1, backoff_s=0.1, max_backoff_s=0.5, max_retry_after_s=1.0)


def _load_policy(settings: InferenceSettings) -> Policy:
    from expres.services.policy.embedded import load_policy

    return load_policy(settings.checkpoint, device=settings.device, traced=settings.traced_forward)


def _memory_client(settings: InferenceSettings) -> AsyncMemoryClient:
    return AsyncMemoryClient(
        settings.memory_url,
        api_key=settings.memory_key_value(),
        timeout=settings.memory_timeout_s,
        retry=MEMORY_RETRY,
        request_id=current_request_id,
        dynamic_headers=relay_headers,
    )


def _introspect(client: AsyncMemoryClient) -> Introspect:
    async def introspect(key: str) -> Principal | None:
        return (await client.introspect_key(key)).principal

    return introspect


async def _background(app: FastAPI, service: InferenceService) -> None:
    """Follow the registry and the pending job, notice memory coming back, drop expired episodes."""
    interval = service.settings.adapter_poll_s
    while True:
        await asyncio.sleep(interval)
        service.episodes.sweep()
        try:
            await service.adapters.poll()
            await service.follow_pending_job()
            await service.maybe_adapt()
        except ServiceError as exc:
            logger.debug("background poll failed: %s", exc.detail)
        except Exception:  # the loop must outlive any one failure
            logger.exception("background poll crashed")


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: InferenceSettings = app.state.settings
    policy: Policy = app.state.policy or await run_in_threadpool(_load_policy, settings)
    client: AsyncMemoryClient = getattr(app.state, "memory_client", None) or _memory_client(settings)
    engine = PolicyEngine(
        policy, settings.max_batch_size, settings.max_batch_wait_ms / 1000, settings.batch_workers
    )
    engine.start()
    memory = MemoryLink(client, settings.memory_retry_after_s)
    trigger = AdaptationTrigger(
        settings.adapt_window,
        settings.adapt_threshold,
        settings.auto_adapt,
        path=settings.inference_dir / "trigger.json",
    )
    adapter_manager = AdapterManager(
        engine,
        memory,
        settings.inference_dir / "adapters",
        trigger,
        settings.max_loaded_adapters,
        settings.canary_rule,
    )
    episode_cache = EpisodeCache(settings.episode_cache_bytes, settings.episode_ttl_s)
    service = InferenceService(settings, engine, memory, episode_cache, trigger, adapter_manager)
    app.state.introspect_key = _introspect(client)
    await adapter_manager.restore()
    await engine.warm_up(settings.image_size)
    app.state.service = service
    task = asyncio.create_task(_background(app, service), name="inference-background")
    try:
        yield
    finally:
        app.state.service = None
        app.state.introspect_key = None
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await run_in_threadpool(engine.stop)
        await client.aclose()


def _register_gauges(app: FastAPI) -> None:
    """With the app, not in the lifespan (a second start of the same app would register them twice);
    they read 0 while no service is loaded."""
    registry = app.state.metrics.registry

    def reader(read: Callable[[InferenceService], float]) -> Callable[[], float]:
        def value() -> float:
            service: InferenceService | None = getattr(app.state, "service", None)
            return float(read(service)) if service is not None else 0.0

        return value

    gauges: tuple[tuple[str, str, Callable[[InferenceService], float]], ...] = (
        (
            "expres_inference_episode_cache_bytes",
            "Bytes held by the episode embedding cache.",
            lambda s: s.episodes.nbytes,
        ),
        (
            "expres_inference_episodes_cached",
            "Running episodes with cached embeddings.",
            lambda s: len(s.episodes),
        ),
        (
            "expres_inference_batches",
            "Forward passes run by the batcher.",
            lambda s: s.engine.batcher.batches_run,
        ),
        (
            "expres_inference_batched_requests",
            "Requests served by the batcher.",
            lambda s: s.engine.batcher.items_run,
        ),
    )
    for name, text, read in gauges:
        Gauge(name, text, registry=registry).set_function(reader(read))
    registry.register(_SiteCollector(app))


class _SiteCollector:
    """Per site: the adapter that serves, its canary's counts and posterior; routes chosen, by how."""

    def __init__(self, app: FastAPI) -> None:
        self.app = app

    def collect(self) -> Iterator[Metric]:
        serving = GaugeMetricFamily(
            "expres_inference_site_adapter",
            "1 for the adapter serving each site.",
            labels=["site", "adapter_id"],
        )
        episodes = GaugeMetricFamily(
            "expres_inference_canary_episodes", "Outcomes counted per canary arm.", labels=["site", "arm"]
        )
        successes = GaugeMetricFamily(
            "expres_inference_canary_successes", "Successes counted per canary arm.", labels=["site", "arm"]
        )
        posterior = GaugeMetricFamily(
            "expres_inference_canary_p_candidate_better",
            "P(candidate >= incumbent) of each site's running canary.",
            labels=["site"],
        )
        routes = CounterMetricFamily(
            "expres_inference_routes", "Routes chosen for new episodes, by how.", labels=["how"]
        )
        steered = CounterMetricFamily(
            "expres_inference_steering_queries",
            "Queries that asked for steering, by whether a stored success was close enough to steer.",
            labels=["outcome"],
        )
        service: InferenceService | None = getattr(self.app.state, "service", None)
        if service is not None:
            for outcome, count in sorted(service.steer_counts.items()):
                steered.add_metric([outcome], count)
            for site, adapter_id in sorted(service.adapters.site_adapters().items()):
                serving.add_metric([site, adapter_id], 1.0)
            for site, canary in sorted(service.adapters.canaries().items()):
                for arm, counts in (("candidate", canary.candidate), ("incumbent", canary.incumbent)):
                    episodes.add_metric([site, arm], counts.episodes)
                    successes.add_metric([site, arm], counts.successes)
                posterior.add_metric([site], canary.p_candidate_better)
            for how, count in sorted(service.route_counts.items()):
                routes.add_metric([how], count)
        yield from (serving, episodes, successes, posterior, routes, steered)


def _readiness(app: FastAPI) -> Mapping[str, str]:
    service: InferenceService | None = getattr(app.state, "service", None)
    if service is None:
        return {"policy": "loading"}
    memory = service.memory.state
    if memory != "ok":
        memory = f"{DEGRADED}: {memory}; /v1/act serves, writes answer 503"
    return {
        "policy": "ok",
        "batcher": "ok" if service.engine.batcher.alive else "stopped",
        "memory": memory,
    }


def create_app(
    settings: InferenceSettings | None = None,
    *,
    policy: Policy | None = None,
    memory_client: AsyncMemoryClient | None = None,
) -> FastAPI:
    """The app; tests may hand in a loaded `policy` and a `memory_client` (e.g. over an ASGI transport)."""
    settings = settings or InferenceSettings.model_validate({})
    app_ref: list[FastAPI] = []
    app = create_service_app(
        service=SERVICE,
        version=VERSION,
        settings=settings,
        routers=[act.router, act_stream.router, episodes.router, adaptations.router, adapters.router],
        lifespan=lifespan,
        readiness=_readiness,
        description=DESCRIPTION,
        key_resolver=memory_key_resolver(lambda: getattr(app_ref[0].state, "introspect_key", None)),
    )
    app_ref.append(app)
    app.state.policy = policy
    app.state.memory_client = memory_client
    _register_gauges(app)
    return app
