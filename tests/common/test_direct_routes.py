"""`@direct` routes skip FastAPI's dependency solving: for every input they answer what the same route
without it answers (status, detail, fields), their dependencies run first, a plain `def` endpoint still
runs off the event loop, and an endpoint that does not fit is refused when the route is built."""

from __future__ import annotations

import threading
from typing import Annotated, Any

import pytest
from fastapi import Depends, Request
from fastapi.responses import Response
from fastapi.testclient import TestClient
from pydantic import BaseModel, Field

from expres.services.common.app import create_service_app
from expres.services.common.auth import CurrentCaller, admits
from expres.services.common.exceptions import UnavailableError
from expres.services.common.routing import api_router, direct
from expres.services.common.settings import ServiceSettings


class Item(BaseModel):
    name: str = Field(min_length=1)
    values: list[float] = Field(min_length=2)


async def get_shelf(request: Request) -> str:
    threads.append(threading.current_thread().name)  # the event loop's thread
    if request.headers.get("x-shelf") == "down":
        raise UnavailableError("the shelf is still loading")
    return request.headers.get("x-shelf", "main")


threads: list[str] = []
Shelf = Annotated[str, Depends(get_shelf)]
router = api_router()


def _answer(item: Item, shelf: str, caller: Any) -> Response:
    body = f'{{"count": {len(item.values)}, "shelf": "{shelf}", "caller": "{caller.name}"}}'
    return Response(body, media_type="application/json")


@router.post("/plain")
@admits("robot")
async def plain(item: Item, shelf: Shelf, caller: CurrentCaller) -> Response:
    return _answer(item, shelf, caller)


@router.post("/direct")
@admits("robot")
@direct
async def direct_route(item: Item, shelf: Shelf, caller: CurrentCaller) -> Response:
    return _answer(item, shelf, caller)


@router.post("/direct-sync")
@admits("robot")
@direct
def direct_sync(item: Item, shelf: Shelf, caller: CurrentCaller) -> Response:
    threads.append(threading.current_thread().name)
    return _answer(item, shelf, caller)


@pytest.fixture(scope="module")
def client() -> TestClient:
    settings = ServiceSettings(api_key="k" * 32)
    return TestClient(create_service_app(service="demo", version="0", settings=settings, routers=[router]))


KEY = {"Authorization": "Bearer " + "k" * 32}
JSON = {**KEY, "content-type": "application/json"}
CASES: list[tuple[bytes, dict[str, str]]] = [
    (b'{"name": "a", "values": [1, 2]}', JSON),
    (b'{"name": "a", "values": [1, 2]}', {**KEY, "content-type": "application/vnd.expres+json"}),
    (b'{"name": "a", "values": [1, 2], "name": "b"}', JSON),  # duplicate key: the last wins
    # accepted in lax mode (a numeric string, infinities, an unknown field), as FastAPI accepts them
    (b'{"name": "a\\u00e9", "values": ["1.5", 2], "other": {"x": [null]}}', JSON),
    (b'{"name": "a", "values": [1e400, -Infinity, 0.5]}', JSON),
    (b'{"name": "a", "values": [1, 2]} ', {**KEY, "content-type": "application/json; charset=utf-8"}),
    (b'{"name": "", "values": [1]}', JSON),  # two fields wrong
    (b'{"values": [1, "x"]}', JSON),
    (b"[1, 2]", JSON),
    (b"", JSON),
    (b'{"name": "a", "values": [1, 2]}', {**KEY, "content-type": "text/plain"}),
    (b'{"name": "a", "values": [1, 2]}', KEY),  # no content type
    (b'{"name": "a", "values": [1, 2]}', {**JSON, "x-shelf": "down"}),  # the dependency's 503 first
    (b"not json", {**JSON, "x-shelf": "down"}),
    (b'{"name": "a", "values": [1, 2]}', {"content-type": "application/json"}),  # no key
]


@pytest.mark.parametrize(("content", "headers"), CASES)
def test_a_direct_route_answers_what_fastapi_answers(
    client: TestClient, content: bytes, headers: dict[str, str]
) -> None:
    plain_answer = client.post("/plain", content=content, headers=headers)
    for path in ("/direct", "/direct-sync"):
        answer = client.post(path, content=content, headers=headers)
        assert answer.status_code == plain_answer.status_code, (path, answer.text, plain_answer.text)
        mine, theirs = answer.json(), plain_answer.json()
        mine.pop("request_id", None), theirs.pop("request_id", None)
        assert mine == theirs


def test_invalid_json_is_a_422_naming_the_body(client: TestClient) -> None:
    for content in (b'{"name": "a", "values": [1, 2', b'{"name": "a", "values": [1, 2]} trailing'):
        answer = client.post("/direct", content=content, headers=JSON)
        assert answer.status_code == 422
        (error,) = answer.json()["errors"]
        assert error["type"] == "json_invalid" and error["field"] == "body"


def test_a_plain_def_endpoint_runs_off_the_event_loop(client: TestClient) -> None:
    threads.clear()
    assert (
        client.post("/direct-sync", content=b'{"name": "a", "values": [1, 2]}', headers=JSON).status_code
        == 200
    )
    assert threads and threads[0] != threading.main_thread().name


def test_an_endpoint_that_does_not_fit_is_refused_when_the_route_is_built() -> None:
    bad = api_router()

    async def needs_a_query(item: Item, limit: int) -> Response:
        return Response()

    async def returns_a_model(item: Item) -> Item:
        return item

    async def two_bodies(item: Item, other: Item) -> Response:
        return Response()

    async def fits(item: Item) -> Response:
        return Response()

    for endpoint, words in (
        (needs_a_query, "parameter 'limit'"),
        (returns_a_model, "must return a Response"),
        (two_bodies, "parameter 'other'"),
    ):
        with pytest.raises(TypeError, match=words):
            bad.post("/x")(admits("robot")(direct(endpoint)))
    with pytest.raises(TypeError, match="would not run"):  # the route's own dependencies
        bad.post("/y", dependencies=[Depends(get_shelf)])(admits("robot")(direct(fits)))
