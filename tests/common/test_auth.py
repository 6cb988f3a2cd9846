"""Keys, roles and relayed callers on a small app built as every service's is."""

from __future__ import annotations

import pytest
from fastapi import Request
from fastapi.testclient import TestClient

from expres.schemas.auth import ON_BEHALF_OF_HEADER, Principal
from expres.services.common import auth
from expres.services.common.app import create_service_app
from expres.services.common.auth import admits, caller_of, key_hash, relay_headers
from expres.services.common.routing import api_router
from expres.services.common.settings import ServiceSettings

router = api_router()


@router.post("/v1/act")
@admits("robot", "operator")
async def act(request: Request) -> dict[str, str | None]:
    caller = caller_of(request)
    return {"name": caller.name, "role": caller.role, "via": caller.via, **relay_headers()}


@router.post("/v1/relayed")
@admits("robot", "service")
async def relayed(request: Request) -> dict[str, str | None]:
    caller = caller_of(request)
    return {"name": caller.name, "role": caller.role, "via": caller.via}


@router.post("/v1/activate")
@admits("operator", audit=True)
async def activate(request: Request) -> dict[str, str]:
    return {"name": caller_of(request).name}


class Directory:
    """The memory's answer about a key, counted."""

    def __init__(self) -> None:
        self.keys = {
            "robot-key": Principal(name="r1", role="robot"),
            "svc-key": Principal(name="inf", role="service"),
        }
        self.keys["op-key"] = Principal(name="alice", role="operator")
        self.asked = 0

    async def __call__(self, key: str) -> Principal | None:
        self.asked += 1
        return self.keys.get(key)


def client(
    directory: Directory | None = None, api_key: str | None = "root", cache_s: float = 5.0
) -> TestClient:
    settings = ServiceSettings(api_key=api_key, auth_keys=directory is not None, auth_cache_s=cache_s)
    app = create_service_app(
        service="demo", version="0", settings=settings, routers=[router], key_resolver=directory
    )
    return TestClient(app)


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def test_a_route_without_declared_roles_is_refused_at_build_time() -> None:
    with pytest.raises(TypeError, match=r"^route /v1/x declares no roles"):

        @api_router().get("/v1/x")
        async def undeclared() -> None: ...


def test_roles_are_checked_and_shown_in_openapi() -> None:
    directory = Directory()
    demo = client(directory)
    assert demo.post("/v1/act", headers=bearer("robot-key")).json()["name"] == "r1"
    refused = demo.post("/v1/activate", headers=bearer("robot-key"))
    assert refused.status_code == 403
    assert (
        refused.json()["detail"]
        == "this route needs the role operator or admin; key 'r1' has the role 'robot'"
    )
    assert demo.post("/v1/activate", headers=bearer("op-key")).json() == {"name": "alice"}
    assert demo.post("/v1/activate", headers=bearer("root")).json() == {"name": "api-key"}
    assert demo.post("/v1/act", headers=bearer("nope")).status_code == 401
    assert demo.post("/v1/act").status_code == 401
    assert demo.get("/metrics", headers=bearer("robot-key")).status_code == 403
    assert demo.get("/metrics", headers=bearer("svc-key")).status_code == 200
    operation = demo.get("/openapi.json", headers=bearer("root")).json()["paths"]["/v1/activate"]["post"]
    assert operation["x-expres-roles"] == ["operator", "admin"] and operation["x-expres-audited"] is True
    assert "403" in operation["responses"]


def test_without_keys_every_caller_is_the_local_admin() -> None:
    open_app = client(api_key=None)
    assert open_app.post("/v1/activate").json() == {"name": "local"}


def test_single_key_mode_knows_only_the_shared_key() -> None:
    single = client(None, api_key="root")
    assert single.post("/v1/activate", headers=bearer("root")).json() == {"name": "api-key"}
    assert single.post("/v1/act", headers=bearer("robot-key")).status_code == 401


def test_a_service_may_relay_its_caller_and_nobody_else_may() -> None:
    demo = client(Directory())
    relayed = {ON_BEHALF_OF_HEADER: "alice:operator"}
    # The relayed name is who the request is for (the audit trail's actor)...
    by_service = demo.post("/v1/relayed", headers={**bearer("svc-key"), **relayed})
    assert by_service.json() == {"name": "alice", "role": "operator", "via": "inf"}
    # ...but the key decides what it may do: a service naming an operator gains no operator rights.
    refused = demo.post("/v1/activate", headers={**bearer("svc-key"), **relayed})
    assert refused.status_code == 403 and "key 'inf' has the role 'service'" in refused.json()["detail"]
    # A robot claiming to relay an operator stays a robot.
    assert demo.post("/v1/relayed", headers={**bearer("robot-key"), **relayed}).json()["name"] == "r1"
    # A malformed relay keeps the service itself as the caller.
    odd = demo.post("/v1/relayed", headers={**bearer("svc-key"), ON_BEHALF_OF_HEADER: "alice:king"})
    assert odd.json() == {"name": "inf", "role": "service", "via": None}


def test_the_served_caller_is_relayed_to_the_memory_calls_made_meanwhile() -> None:
    demo = client(Directory())
    answer = demo.post("/v1/act", headers=bearer("op-key")).json()
    assert answer[ON_BEHALF_OF_HEADER] == "alice:operator"


def test_answers_are_cached_for_auth_cache_s_then_asked_again(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [1000.0]
    monkeypatch.setattr(auth.time, "monotonic", lambda: now[0])
    directory = Directory()
    demo = client(directory, cache_s=5.0)
    for _ in range(3):
        assert demo.post("/v1/act", headers=bearer("robot-key")).status_code == 200
    assert directory.asked == 1
    del directory.keys["robot-key"]  # revoked
    now[0] += 4.9
    assert demo.post("/v1/act", headers=bearer("robot-key")).status_code == 200
    now[0] += 0.2
    assert demo.post("/v1/act", headers=bearer("robot-key")).status_code == 401
    assert directory.asked == 2


def test_keys_are_stored_as_their_sha256() -> None:
    assert key_hash("abc") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


def test_auth_keys_without_a_resolver_is_a_configuration_error() -> None:
    with pytest.raises(ValueError, match="no key resolver"):
        create_service_app(service="demo", version="0", settings=ServiceSettings(auth_keys=True), routers=[])
