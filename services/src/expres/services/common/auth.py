"""Who is calling, and may they: bearer keys, roles per route, the caller of a relayed request.

Three ways a service can run:
- no key configured: open, every caller is the local admin (the services then bind loopback only);
- `EXPRES_API_KEY` alone: one shared key, the admin (one-machine use);
- `EXPRES_AUTH_KEYS=true`: keys the memory service issued (`expres keys create`), each with a role; the
  memory looks them up in its database (shared by its replicas), the other services ask the memory and
  keep each answer for `auth_cache_s` seconds, so a revoked key is refused everywhere within that bound.
  `EXPRES_API_KEY` stays valid beside them, as the admin. A robot key may be bound to one site: it then
  acts, reports and demonstrates for that site only and reads only that site's jobs and adapters
  (`Caller.site_for`, `Caller.sees`, applied by the routes that take a site).

Each route declares the roles it admits with `@admits(...)` under its router decorator; the route class
(`expres.services.common.routing`) turns that into the check and into `x-expres-roles` in the OpenAPI
document, and refuses to build a route that declares none. A refusal is 401 for a missing or unknown
key and 403 naming the roles the route needs.
"""

from __future__ import annotations

import hashlib
import hmac
import time
from collections.abc import Callable, Collection, Mapping
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Annotated, Any, Protocol

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException
from starlette.requests import HTTPConnection

from expres.schemas.auth import ON_BEHALF_OF_HEADER, ROLES, Principal, Role
from expres.services.common.exceptions import ForbiddenError
from expres.services.common.limits import Budget, RateLimiter, retry_after_header

# Health checks stay open so that orchestrators (docker, `expres up`) can probe without the secret.
PUBLIC_PATHS = frozenset({"/healthz", "/readyz"})
ACCESS_ATTRIBUTE = "__expres_access__"
SINGLE_KEY_NAME = "api-key"  # how the audit trail names the caller of EXPRES_API_KEY

_bearer = HTTPBearer(
    auto_error=False, description="An API key: EXPRES_API_KEY or one `expres keys create` made."
)
BearerCredentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


@dataclass(frozen=True)
class Caller:
    """The principal of a request; `via` is the service key that relayed it on `name`'s behalf.

    A relayed caller is who the audit trail names; what the request may do is still decided by the key
    that was presented (`key_role`): a service cannot gain an operator's rights by naming one. `site`:
    the one site the presented key is bound to (None: every site); a relayed caller has none, because
    the relaying service already held its caller to that caller's site."""

    name: str
    role: Role
    via: str | None = None
    via_role: Role | None = None
    site: str | None = None

    @property
    def key_role(self) -> Role:
        return self.via_role if self.via_role is not None else self.role

    def site_for(self, named: str | None, field: str = "site") -> str | None:
        """The site a request acts for: what it names, or for a key bound to a site that site alone (a
        request naming another is refused with 403 naming `field`)."""
        if self.site is None:
            return named
        if named is not None and named != self.site:
            raise ForbiddenError(
                field, f"key {self.name!r} is bound to site {self.site!r} and may not act for {named!r}"
            )
        return self.site

    def sees(self, site: str | None) -> bool:
        """Whether this caller may read what belongs to `site` (a job, an adapter)."""
        return self.site is None or site == self.site


LOCAL_ADMIN = Caller("local", "admin")
# The caller of the request being served, for the calls a service makes to the memory meanwhile.
_current_caller: ContextVar[Caller | None] = ContextVar("expres_caller", default=None)


def key_hash(key: str) -> str:
    """What is stored of a key. Keys are 256-bit random strings, so one SHA-256 suffices: there is no
    password to guess, only a hash to match."""
    return hashlib.sha256(key.encode()).hexdigest()


class KeyResolver(Protocol):
    async def __call__(self, key: str) -> Principal | None: ...


@dataclass(frozen=True)
class RouteAccess:
    roles: frozenset[Role]
    audit: bool
    limit: Budget | None = None  # the rate budget each call draws on (expres.services.common.limits)

    def __post_init__(self) -> None:
        unknown = sorted(set(self.roles) - set(ROLES))
        if unknown:
            raise ValueError(f"unknown roles {unknown}; roles are {list(ROLES)}")

    async def check(self, request: Request) -> None:
        self.admit(caller_of(request), getattr(request.app.state, "limiter", None))

    def admit(self, caller: Caller, limiter: RateLimiter | None) -> None:
        """403 unless the caller's key has one of the roles; 429 when its rate budget is spent (no limiter:
        the roles alone, as at a stream's handshake)."""
        if caller.key_role not in self.roles:
            needed = " or ".join(r for r in ROLES if r in self.roles)
            key = caller.via or caller.name
            raise HTTPException(
                403, f"this route needs the role {needed}; key {key!r} has the role {caller.key_role!r}"
            )
        if self.limit is None or limiter is None or caller.via is not None:
            return
        wait = limiter.take(caller.name, caller.role, self.limit)
        if wait is not None:
            rate = limiter.rates[(caller.role, self.limit)]
            raise HTTPException(
                429,
                f"rate limit: key {caller.name!r} (role {caller.role}) may make {rate.per_s:g} {self.limit} "
                f"calls per second (burst {rate.burst:g}); retry after {wait:.2f} s",
                headers={"Retry-After": retry_after_header(wait)},
            )

    def openapi(self) -> dict[str, Any]:
        extra: dict[str, Any] = {
            "x-expres-roles": [r for r in ROLES if r in self.roles],
            "x-expres-audited": self.audit,
        }
        if self.limit is not None:
            extra["x-expres-rate-budget"] = self.limit
        return extra


def admits(
    *roles: Role, audit: bool = False, limit: Budget | None = None
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Declare who may call the route below (admin always may); `audit`: every call, refused or not,
    goes to the audit trail; `limit`: the per-key rate budget each call draws on. Put it under the
    router's decorator."""
    access = RouteAccess(frozenset((*roles, "admin")), audit, limit)

    def mark(endpoint: Callable[..., Any]) -> Callable[..., Any]:
        setattr(endpoint, ACCESS_ATTRIBUTE, access)
        return endpoint

    return mark


def route_access(endpoint: Callable[..., Any]) -> RouteAccess | None:
    return getattr(endpoint, ACCESS_ATTRIBUTE, None)


def caller_of(request: Request) -> Caller:
    caller = getattr(request.state, "caller", None)
    return caller if isinstance(caller, Caller) else LOCAL_ADMIN


async def _current_caller_dependency(request: Request) -> Caller:
    return caller_of(request)


# A route parameter: who is calling (authenticated before the route runs).
CurrentCaller = Annotated[Caller, Depends(_current_caller_dependency)]


class Authenticator:
    """The app-wide dependency: who the bearer key is, on `request.state.caller`."""

    def __init__(
        self,
        api_key: str | None,
        resolver: KeyResolver | None = None,
        cache_s: float = 5.0,
        public_paths: Collection[str] = PUBLIC_PATHS,
    ) -> None:
        self.api_key = api_key
        self.resolver = resolver
        self.cache_s = cache_s
        self.public_paths = frozenset(public_paths)
        self._cache: dict[str, tuple[float, Principal | None]] = {}

    @property
    def enforced(self) -> bool:
        return self.api_key is not None or self.resolver is not None

    async def __call__(self, request: Request, credentials: BearerCredentials) -> None:
        if isinstance(getattr(request.state, "caller", None), Caller):
            return  # the route authenticated it before reading the body (authenticate_early)
        token = None if credentials is None else credentials.credentials
        request.state.caller = await self.caller(request, token)

    async def caller(self, connection: HTTPConnection, token: str | None) -> Caller:
        """Who presents `token` on this request or websocket handshake (401 when no one), set as the
        caller that the memory calls made meanwhile relay."""
        if not self.enforced or connection.url.path in self.public_paths:
            return LOCAL_ADMIN
        if token is None:
            raise HTTPException(
                401,
                "missing bearer token: send `Authorization: Bearer <key>`",
                headers={"WWW-Authenticate": "Bearer"},
            )
        caller = await self._caller(token)
        if caller is None:
            raise HTTPException(
                401, "invalid or revoked bearer token", headers={"WWW-Authenticate": "Bearer"}
            )
        relayed = connection.headers.get(ON_BEHALF_OF_HEADER)
        if relayed and caller.role == "service":
            caller = _relayed(relayed, caller)
        _current_caller.set(caller)
        return caller

    async def authenticate_early(self, request: Request) -> None:
        """What the app-wide dependency does, from the raw header: a route calls it before its body is
        read, so that a refused or rate-limited call never costs its upload."""
        credentials = await _bearer(request)
        await self(request, credentials)

    async def _caller(self, key: str) -> Caller | None:
        # Constant-time comparison: the time to refuse a key says nothing about how close it was.
        if self.api_key is not None and hmac.compare_digest(key.encode(), self.api_key.encode()):
            return Caller(SINGLE_KEY_NAME, "admin")
        if self.resolver is None:
            return None
        digest = key_hash(key)
        now = time.monotonic()
        cached = self._cache.get(digest)
        if cached is not None and cached[0] > now:
            principal = cached[1]
        else:
            principal = await self.resolver(key)
            if len(self._cache) > 10_000:  # unknown keys must not grow it without bound
                self._cache.clear()
            self._cache[digest] = (now + self.cache_s, principal)
        return None if principal is None else Caller(principal.name, principal.role, site=principal.site)


def bearer_token(connection: HTTPConnection) -> str | None:
    """The key of an `Authorization: Bearer <key>` header (a websocket handshake's, which FastAPI's
    dependencies do not see); None without one."""
    scheme, _, token = connection.headers.get("authorization", "").partition(" ")
    return (token.strip() if scheme.lower() == "bearer" else "") or None


def _relayed(header: str, service: Caller) -> Caller:
    """`name:role` of the caller a service relays; a malformed header keeps the service as the caller."""
    name, _, role = header.partition(":")
    if not name or role not in ROLES:
        return service
    return Caller(name[:100], role, via=service.name, via_role=service.role)


def relay_headers() -> Mapping[str, str]:
    """The header a service adds to the memory calls it makes while serving a request: who asked (the
    memory records that name in its audit trail, and trusts it from a service key only)."""
    caller = _current_caller.get()
    if caller is None or caller is LOCAL_ADMIN:
        return {}
    return {ON_BEHALF_OF_HEADER: f"{caller.name}:{caller.role}"}
