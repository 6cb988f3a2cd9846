"""What the sync and async clients share: a `Call` (one endpoint invocation, built by pure functions),
request building, response interpretation, and the two small send loops that apply the retry policy.

Endpoint modules only build `Call`s; the clients only send them. So a method exists once as a builder,
and the sync and async clients are thin mirrors over the same builders.

Several base URLs (replicas of one service: `MemoryClient(["http://m1:8001", "http://m2:8001"])`, or
one comma-separated string as a setting gives it) make the client fail over: a call whose attempt the
retry policy would retry goes at once to the next replica (then, after a whole round, with backoff),
and the replica that last answered is tried first next time. A call that is not idempotent moves on
only when its connection was refused (nothing was sent), never after it may have been received.
"""

from __future__ import annotations

import asyncio
import random
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, ClassVar, Generic, TypeVar
from urllib.parse import quote

import httpx
import numpy as np
from pydantic import BaseModel, TypeAdapter
from typing_extensions import Self

from expres.clients.sdk.errors import REQUEST_ID_HEADER, RequestTimeout, TransportError, api_error
from expres.clients.sdk.retry import RETRYABLE_STATUSES, RetryPolicy, parse_retry_after, retry_delay
from expres.schemas import defaults
from expres.schemas.common import HealthResponse, ReadinessResponse

T = TypeVar("T")
HttpT = TypeVar("HttpT", httpx.Client, httpx.AsyncClient)
ModelT = TypeVar("ModelT", bound=BaseModel)

DEFAULT_TIMEOUT_S = 10.0
USER_AGENT = "expres-sdk/0.1"
IDEMPOTENT_METHODS = frozenset({"GET", "HEAD", "OPTIONS", "PUT", "DELETE"})


@dataclass(frozen=True)
class Call(Generic[T]):
    """One endpoint invocation: what to send and how to read the answer.

    `idempotent` defaults to what the method says; a POST that only reads (retrieve, batches) sets it.
    `answer_statuses` are error statuses whose body is still the answer (`/readyz` says 503 with a
    ReadinessResponse), so they are parsed, not raised and not retried."""

    method: str
    path: str
    parse: Callable[[httpx.Response], T]
    params: Mapping[str, Any] | None = None
    content: bytes | None = None
    content_type: str = "application/json"
    idempotent: bool | None = None
    answer_statuses: frozenset[int] = frozenset()
    timeout: float | None = None

    @property
    def retryable(self) -> bool:
        return self.method in IDEMPOTENT_METHODS if self.idempotent is None else self.idempotent


def json_body(model: BaseModel) -> bytes:
    return model.model_dump_json().encode()


def parse_as(model: type[T]) -> Callable[[httpx.Response], T]:
    """A parser that validates the JSON answer as `model` (a pydantic model or any type, e.g. a list)."""
    adapter: TypeAdapter[T] = TypeAdapter(model)
    return lambda response: adapter.validate_json(response.content)


def read_bytes(response: httpx.Response) -> bytes:
    return response.content


def read_nothing(response: httpx.Response) -> None:
    return None


def query(**values: Any) -> dict[str, Any]:
    """Query parameters without the unset ones (None), so the server's defaults apply."""
    return {name: value for name, value in values.items() if value is not None}


def path_segment(value: str) -> str:
    """A path segment from a free-form id: `/`, `?`, `#` and the like are percent-encoded."""
    if not value:
        raise ValueError("an id in a URL path must not be empty")
    return quote(value, safe="")


def plain(value: Any) -> Any:
    """Numpy arrays and scalars (nested in dicts and lists too) as JSON-ready Python values, so an
    embedding or an action chunk can be passed as the array it already is."""
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    if isinstance(value, Mapping):
        return {key: plain(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [plain(item) for item in value]
    return value


def request_model(model: type[ModelT], request: ModelT | None, fields: Mapping[str, Any]) -> ModelT:
    """`request` as given, or `model` built from keyword fields: validated here, before any I/O, so a
    typo is a pydantic ValidationError naming the field rather than a round trip."""
    if request is not None and fields:
        raise TypeError(f"pass either a {model.__name__} or its fields as keywords, not both")
    if request is None:
        return model.model_validate(plain(dict(fields)))
    if not isinstance(request, model):
        raise TypeError(f"expected a {model.__name__}, got {type(request).__name__}")
    return request


def healthz() -> Call[HealthResponse]:
    return Call("GET", "/healthz", parse_as(HealthResponse))


def readyz() -> Call[ReadinessResponse]:
    """Not ready is an answer (`ready: false` and the failing checks), not an error."""
    return Call("GET", "/readyz", parse_as(ReadinessResponse), answer_statuses=frozenset({503}))


def base_urls_of(base_url: str | Sequence[str] | None) -> tuple[str | None, ...]:
    """The replicas' base URLs: a sequence, or one string with comma-separated URLs; (None,): the
    http client's own base URL."""
    if base_url is None:
        return (None,)
    urls = base_url.split(",") if isinstance(base_url, str) else list(base_url)
    cleaned = tuple(url.strip().rstrip("/") for url in urls if url.strip())
    if not cleaned:
        raise ValueError(f"base_url: expected at least one URL, got {base_url!r}")
    return cleaned


class Replicas:
    """The order in which a call tries the base URLs: the one that answered last first, then the rest."""

    def __init__(self, urls: tuple[str | None, ...]) -> None:
        self.urls = urls
        self._preferred = 0

    def rotation(self) -> list[str | None]:
        first = self._preferred
        return [self.urls[(first + i) % len(self.urls)] for i in range(len(self.urls))]

    def answered(self, url: str | None) -> None:
        self._preferred = self.urls.index(url)


def may_fail_over(call: Call[Any], exc: httpx.TransportError | None, status_code: int | None) -> bool:
    """Whether the next replica may get this call: what the retry policy would retry, or, for a call
    that is not idempotent, a connection that was never made (so the request never left). A status
    that is the call's answer (`/readyz` saying 503, not ready) is that replica's answer: no fail-over."""
    if status_code in call.answer_statuses:
        return False
    if call.retryable:
        return exc is not None or status_code in RETRYABLE_STATUSES
    return isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout)


@dataclass(frozen=True)
class ClientOptions:
    base_url: str | None
    api_key: str | None = None
    timeout: httpx.Timeout = field(default_factory=lambda: httpx.Timeout(DEFAULT_TIMEOUT_S))
    retry: RetryPolicy = field(default_factory=RetryPolicy)
    headers: Mapping[str, str] = field(default_factory=dict)
    # Called once per call, e.g. the serving request's id, so one id follows a request across services.
    request_id: Callable[[], str | None] | None = None
    # Called once per call for headers that depend on the moment, e.g. whom a service is serving.
    dynamic_headers: Callable[[], Mapping[str, str]] | None = None
    rng: random.Random = field(default_factory=random.Random)


def build_request(
    http: httpx.Client | httpx.AsyncClient,
    options: ClientOptions,
    call: Call[Any],
    base_url: str | None = None,
    request_id: str | None = None,
) -> httpx.Request:
    """The request of a call to `base_url` (default: the options'); retries and fail-overs send it
    again with the same request id, so one id names the call in every replica's logs."""
    if request_id is None:
        request_id = (options.request_id() if options.request_id else None) or uuid.uuid4().hex
    headers = {"User-Agent": USER_AGENT, REQUEST_ID_HEADER: request_id, **options.headers}
    if options.dynamic_headers is not None:
        headers.update(options.dynamic_headers())
    if options.api_key:
        headers["Authorization"] = f"Bearer {options.api_key}"
    if call.content is not None:
        headers["Content-Type"] = call.content_type
    base_url = options.base_url if base_url is None else base_url
    url = call.path if base_url is None else base_url.rstrip("/") + call.path
    timeout = options.timeout if call.timeout is None else httpx.Timeout(call.timeout)
    return http.build_request(
        call.method, url, params=call.params, content=call.content, headers=headers, timeout=timeout
    )


def _is_answer(call: Call[Any], response: httpx.Response) -> bool:
    return response.status_code < 400 or response.status_code in call.answer_statuses


def delay_after_answer(
    options: ClientOptions, call: Call[Any], retry: int, response: httpx.Response
) -> float | None:
    if _is_answer(call, response):
        return None
    return retry_delay(
        options.retry,
        idempotent=call.retryable,
        retry=retry,
        status_code=response.status_code,
        retry_after_s=parse_retry_after(response.headers.get("Retry-After")),
        rng=options.rng,
    )


def delay_after_failure(options: ClientOptions, call: Call[Any], retry: int) -> float | None:
    return retry_delay(
        options.retry, idempotent=call.retryable, retry=retry, status_code=None, rng=options.rng
    )


def finish(call: Call[T], response: httpx.Response) -> T:
    """The parsed answer, or the APIError of an error status."""
    if not _is_answer(call, response):
        raise api_error(response, parse_retry_after(response.headers.get("Retry-After")))
    return call.parse(response)


def transport_failure(request: httpx.Request, exc: httpx.TransportError, attempts: int) -> TransportError:
    kind = RequestTimeout if isinstance(exc, httpx.TimeoutException) else TransportError
    what = "timed out" if kind is RequestTimeout else "failed"
    tries = f" (after {attempts} attempts)" if attempts > 1 else ""
    return kind(
        f"{request.method} {request.url} {what}{tries}: {type(exc).__name__}: {exc}",
        method=request.method,
        url=str(request.url),
        request_id=request.headers.get(REQUEST_ID_HEADER),
    )


class _ClientBase(Generic[HttpT]):
    """Options and the httpx client. A client passed in (one over `httpx.ASGITransport`, the
    `expres.clients.sdk.testing.in_process_client` of a TestClient, or one shared by several SDK clients) is
    used as is and not closed here; its base URL applies when `base_url` is None."""

    DEFAULT_BASE_URL = defaults.INFERENCE_URL
    _http_type: ClassVar[type[httpx.Client] | type[httpx.AsyncClient]]

    def __init__(
        self,
        base_url: str | Sequence[str] | None = None,
        *,
        api_key: str | None = None,
        timeout: float | httpx.Timeout | None = DEFAULT_TIMEOUT_S,
        retries: int = 3,
        retry: RetryPolicy | None = None,
        http_client: HttpT | None = None,
        headers: Mapping[str, str] | None = None,
        request_id: Callable[[], str | None] | None = None,
        dynamic_headers: Callable[[], Mapping[str, str]] | None = None,
        verify: bool | str = True,
    ) -> None:
        """`verify`: check the server's TLS certificate (the default) against the system's authorities,
        or against the CA bundle at this path (a private CA); False turns the check off."""
        if http_client is not None and not isinstance(http_client, self._http_type):
            given = f"{type(http_client).__module__}.{type(http_client).__name__}"
            raise TypeError(
                f"http_client must be an {self._http_type.__module__}.{self._http_type.__name__}, got {given}; "
                "wrap a Starlette TestClient with expres.clients.sdk.testing.in_process_client(test_client)"
            )
        if http_client is None and base_url is None:
            base_url = self.DEFAULT_BASE_URL
        self._replicas = Replicas(base_urls_of(base_url))
        self._options = ClientOptions(
            base_url=self._replicas.urls[0],
            api_key=api_key or None,
            timeout=timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout),
            retry=retry or RetryPolicy(max_retries=retries),
            headers=dict(headers or {}),
            request_id=request_id,
            dynamic_headers=dynamic_headers,
        )
        self._verify = verify
        self._owns_http = http_client is None
        self._http: HttpT = http_client if http_client is not None else self._open()

    @property
    def base_url(self) -> str:
        """The base URL the next call tries first."""
        return self._replicas.rotation()[0] or str(self._http.base_url)

    @property
    def base_urls(self) -> tuple[str, ...]:
        return tuple(url or str(self._http.base_url) for url in self._replicas.urls)

    def _next_attempt(
        self, call: Call[Any], request: httpx.Request, rotation: list[str | None], hop: int
    ) -> httpx.Request:
        """The same request (same id) to the replica after `rotation[hop - 1]`."""
        request_id = request.headers.get(REQUEST_ID_HEADER)
        return build_request(self._http, self._options, call, rotation[hop % len(rotation)], request_id)

    def _open(self) -> HttpT:
        raise NotImplementedError


class SyncClientBase(_ClientBase[httpx.Client]):
    _http_type = httpx.Client

    def _open(self) -> httpx.Client:
        return httpx.Client(timeout=self._options.timeout, verify=self._verify)

    def _send(self, call: Call[T]) -> T:
        rotation = self._replicas.rotation()
        request = build_request(self._http, self._options, call, rotation[0])
        retry = hop = sent = 0
        while True:
            sent += 1
            try:
                response = self._http.send(request)
            except httpx.TransportError as exc:
                if hop + 1 < len(rotation) and may_fail_over(call, exc, None):
                    hop += 1  # the first round through the replicas: no wait
                    request = self._next_attempt(call, request, rotation, hop)
                    continue
                delay = delay_after_failure(self._options, call, retry)
                if delay is None:
                    raise transport_failure(request, exc, sent) from exc
            else:
                if hop + 1 < len(rotation) and may_fail_over(call, None, response.status_code):
                    hop += 1
                    request = self._next_attempt(call, request, rotation, hop)
                    continue
                delay = delay_after_answer(self._options, call, retry, response)
                if delay is None:
                    self._replicas.answered(rotation[hop % len(rotation)])
                    return finish(call, response)
            time.sleep(delay)
            retry += 1
            if len(rotation) > 1:
                hop += 1
                request = self._next_attempt(call, request, rotation, hop)

    def close(self) -> None:
        if self._owns_http:
            self._http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class AsyncClientBase(_ClientBase[httpx.AsyncClient]):
    _http_type = httpx.AsyncClient

    def _open(self) -> httpx.AsyncClient:
        return httpx.AsyncClient(timeout=self._options.timeout, verify=self._verify)

    async def _send(self, call: Call[T]) -> T:
        rotation = self._replicas.rotation()
        request = build_request(self._http, self._options, call, rotation[0])
        retry = hop = sent = 0
        while True:
            sent += 1
            try:
                response = await self._http.send(request)
            except httpx.TransportError as exc:
                if hop + 1 < len(rotation) and may_fail_over(call, exc, None):
                    hop += 1  # the first round through the replicas: no wait
                    request = self._next_attempt(call, request, rotation, hop)
                    continue
                delay = delay_after_failure(self._options, call, retry)
                if delay is None:
                    raise transport_failure(request, exc, sent) from exc
            else:
                if hop + 1 < len(rotation) and may_fail_over(call, None, response.status_code):
                    hop += 1
                    request = self._next_attempt(call, request, rotation, hop)
                    continue
                delay = delay_after_answer(self._options, call, retry, response)
                if delay is None:
                    self._replicas.answered(rotation[hop % len(rotation)])
                    return finish(call, response)
            await asyncio.sleep(delay)
            retry += 1
            if len(rotation) > 1:
                hop += 1
                request = self._next_attempt(call, request, rotation, hop)

    async def aclose(self) -> None:
        if self._owns_http:
            await self._http.aclose()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()
