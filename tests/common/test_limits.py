"""Per-key token buckets: 429 with Retry-After past a role's budget, other keys untouched."""

from __future__ import annotations

import pytest
from fastapi import Request
from fastapi.testclient import TestClient

from expres.schemas.auth import ON_BEHALF_OF_HEADER, Principal
from expres.services.common.app import create_service_app
from expres.services.common.auth import admits, caller_of
from expres.services.common.limits import Rate, RateLimiter, parse_limits
from expres.services.common.routing import api_router
from expres.services.common.settings import ServiceSettings

router = api_router()


@router.post("/v1/outcome")
@admits("robot", "service", limit="write")
async def outcome(request: Request) -> dict[str, str]:
    return {"name": caller_of(request).name}


@router.post("/v1/read")
@admits("robot")
async def read() -> dict[str, str]:
    return {}


KEYS = {
    "k1": Principal(name="arm-1", role="robot"),
    "k2": Principal(name="arm-2", role="robot"),
    "svc": Principal(name="inference-1", role="service"),
}


async def directory(key: str) -> Principal | None:
    return KEYS.get(key)


def client(**limits: str) -> TestClient:
    settings = ServiceSettings(
        auth_keys=True, rate_limits={k.replace("_", "."): v for k, v in limits.items()}
    )
    return TestClient(
        create_service_app(
            service="demo", version="0", settings=settings, routers=[router], key_resolver=directory
        )
    )


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def test_limits_parse_rate_and_burst_and_refuse_nonsense() -> None:
    assert parse_limits({"robot.act": "50/s", "robot.write": "2/s burst 9"}) == {
        ("robot", "act"): Rate(50, 100),
        ("robot", "write"): Rate(2, 9),
    }
    assert parse_limits({"robot.write": "0.2/s"})[("robot", "write")] == Rate(0.2, 1)
    for bad in (
        {"robot.read": "5/s"},
        {"robot.act": "fast"},
        {"robot.act": "5/s burst"},
        {"robot.act": "0/s"},
    ):
        with pytest.raises(ValueError, match="robot"):
            parse_limits(bad)
    with pytest.raises(ValueError, match="rate_limits"):
        ServiceSettings(rate_limits={"robot.act": "lots"})


def test_a_bucket_refills_at_its_rate() -> None:
    now = [0.0]
    limiter = RateLimiter({("robot", "act"): Rate(2.0, 3.0)}, clock=lambda: now[0])
    assert [limiter.take("a", "robot", "act") for _ in range(3)] == [None, None, None]
    assert limiter.take("a", "robot", "act") == pytest.approx(0.5)
    assert limiter.take("b", "robot", "act") is None  # its own bucket
    assert limiter.take("a", "operator", "act") is None  # no rate for the role: unlimited
    now[0] += 0.5
    assert limiter.take("a", "robot", "act") is None
    assert limiter.refused == {"act": 1, "write": 0}


def test_a_flooding_key_gets_429_with_retry_after_and_the_others_do_not() -> None:
    demo = client(robot_write="1/s burst 3")
    answers = [demo.post("/v1/outcome", headers=bearer("k1")).status_code for _ in range(5)]
    assert answers == [200, 200, 200, 429, 429]
    refused = demo.post("/v1/outcome", headers=bearer("k1"))
    assert refused.headers["Retry-After"] == "1"
    assert refused.json()["detail"].startswith(
        "rate limit: key 'arm-1' (role robot) may make 1 write calls per second"
    )
    assert demo.post("/v1/outcome", headers=bearer("k2")).status_code == 200
    assert demo.post("/v1/read", headers=bearer("k1")).status_code == 200  # a route without a budget
    operation = demo.get("/openapi.json", headers=bearer("k1")).json()["paths"]["/v1/outcome"]["post"]
    assert operation["x-expres-rate-budget"] == "write" and "429" in operation["responses"]


def test_a_relayed_call_was_counted_where_the_robot_called() -> None:
    demo = client(robot_write="1/s burst 1", service_write="1/s burst 1")
    relayed = {**bearer("svc"), ON_BEHALF_OF_HEADER: "arm-1:robot"}
    assert [demo.post("/v1/outcome", headers=relayed).status_code for _ in range(3)] == [200, 200, 200]
    assert [demo.post("/v1/outcome", headers=bearer("svc")).status_code for _ in range(2)] == [200, 429]


def test_no_limits_when_turned_off() -> None:
    demo = client()  # rate_limits {}: off
    assert {demo.post("/v1/outcome", headers=bearer("k1")).status_code for _ in range(200)} == {200}
