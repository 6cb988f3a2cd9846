"""`create_service_app`: a FastAPI app with the project's conventions wired in one place."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractAsyncContextManager
from typing import Any

from fastapi import APIRouter, Depends, FastAPI
from fastapi.responses import JSONResponse

from expres.schemas.common import ErrorResponse, HealthResponse, ReadinessResponse
from expres.services.common.audit import AuditMiddleware, AuditSink
from expres.services.common.auth import Authenticator, KeyResolver, RouteAccess
from expres.services.common.errors import install_error_handlers
from expres.services.common.limits import RateLimiter, parse_limits
from expres.services.common.metrics import HttpMetrics, metrics_endpoint
from expres.services.common.middleware import BodySizeLimitMiddleware, RequestContextMiddleware
from expres.services.common.settings import ServiceSettings

# Returns each component's state; the service is ready when every value is "ok" or degraded.
ReadinessCheck = Callable[[FastAPI], Mapping[str, str]]
# A check whose state starts with this serves with less (the inference service without its memory
# service still acts): the service stays ready, so a load balancer keeps sending it traffic.
DEGRADED = "degraded"

# Documented on every route so the OpenAPI schema shows the error body clients receive.
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in (
        (401, "Missing, unknown or revoked bearer token."),
        (413, "Request body over the configured size limit."),
        (422, "Invalid input; `detail` and `errors` name each offending field."),
        (
            503,
            "Not ready yet (still loading) or a dependency is down; nothing was stored, retry after "
            "Retry-After.",
        ),
    )
}


def create_service_app(
    *,
    service: str,
    version: str,
    settings: ServiceSettings,
    routers: Sequence[APIRouter] = (),
    lifespan: Callable[[FastAPI], AbstractAsyncContextManager[None]] | None = None,
    readiness: ReadinessCheck | None = None,
    description: str = "",
    body_limit_overrides: Mapping[str, int] | None = None,
    key_resolver: KeyResolver | None = None,
    audit_sink: AuditSink | None = None,
) -> FastAPI:
    """Builds the app: auth on every route (not /healthz, /readyz), error format, request ids, JSON
    access logs, Prometheus `/metrics`, body-size limit, and the given routers. `app.state.settings`
    and `app.state.metrics` are set for the routes and the lifespan. `key_resolver` says who an issued
    key is; it is used when `settings.auth_keys` is on. `audit_sink` records the calls of audited routes."""
    authenticator = Authenticator(
        settings.api_key_value(),
        key_resolver if settings.auth_keys else None,
        cache_s=settings.auth_cache_s,
    )
    if settings.auth_keys and key_resolver is None:
        raise ValueError(f"EXPRES_AUTH_KEYS is on but the {service} service was given no key resolver")
    app = FastAPI(
        title=f"ExpReS {service} service",
        version=version,
        description=description,
        lifespan=lifespan,
        dependencies=[Depends(authenticator)],
        responses=ERROR_RESPONSES,
    )
    metrics = HttpMetrics.create(service)
    app.state.settings = settings
    app.state.service_name = service
    app.state.metrics = metrics
    app.state.authenticator = authenticator
    app.state.limiter = RateLimiter(parse_limits(settings.rate_limits)) if settings.rate_limits else None
    install_error_handlers(app)
    # Added innermost first: the request-context middleware wraps everything, 413s included.
    app.add_middleware(
        BodySizeLimitMiddleware, max_bytes=settings.max_request_bytes, overrides=body_limit_overrides
    )
    if audit_sink is not None:
        app.add_middleware(AuditMiddleware, sink=audit_sink)
    app.add_middleware(RequestContextMiddleware, service=service, metrics=metrics)

    @app.get(
        "/healthz", response_model=HealthResponse, tags=["health"], summary="Liveness: the process answers."
    )
    async def healthz() -> HealthResponse:
        return HealthResponse(service=service, version=version)

    @app.get(
        "/readyz",
        response_model=ReadinessResponse,
        tags=["health"],
        summary="Readiness: every component loaded and every dependency reachable or degraded (else 503).",
        responses={503: {"model": ReadinessResponse, "description": "Not ready; `checks` says why."}},
    )
    async def readyz() -> JSONResponse:
        checks = dict(readiness(app)) if readiness is not None else {}
        degraded = [name for name, state in checks.items() if state.startswith(DEGRADED)]
        ready = all(state == "ok" or name in degraded for name, state in checks.items())
        body = ReadinessResponse(ready=ready, service=service, degraded=degraded, checks=checks)
        return JSONResponse(body.model_dump(), status_code=200 if ready else 503)

    # A regular route (not `add_route`) so the app-wide auth dependency covers it too.
    scrapers = RouteAccess(frozenset({"operator", "service", "admin"}), audit=False)
    app.add_api_route(
        "/metrics",
        metrics_endpoint(metrics.registry),
        methods=["GET"],
        include_in_schema=False,
        dependencies=[Depends(scrapers.check)],
    )
    for router in routers:
        app.include_router(router)
    return app
