"""`ExpresClient` / `AsyncExpresClient` against the real inference app (tiny embedded policy) backed by
the real memory app: actions, outcomes, demonstrations, adaptations, adapters, OpenVLA's /act."""

from __future__ import annotations

import io
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pydantic import ValidationError

from expres.clients.sdk import (
    AsyncExpresClient,
    Conflict,
    ExpresClient,
    NotFound,
    Unauthorized,
    ValidationFailed,
    WaitTimeout,
)
from expres.clients.sdk.testing import in_process_client
from expres.services.policy.embedded import EmbeddedPolicy, load_policy
from tests.support.policy import make_tiny_checkpoint
from tests.support.services import running_services, running_services_sync

pytestmark = pytest.mark.anyio
INSTRUCTION = "put the mug on the plate"


@pytest.fixture(scope="module")
def policy(tmp_path_factory: pytest.TempPathFactory) -> EmbeddedPolicy:
    return load_policy(make_tiny_checkpoint(tmp_path_factory.mktemp("policy") / "tiny"))


@pytest.fixture
async def robot(tmp_path: Path, policy: EmbeddedPolicy) -> AsyncIterator[AsyncExpresClient]:
    async with running_services(tmp_path, policy) as http, AsyncExpresClient(http_client=http) as client:
        yield client


def frame(seed: int = 0, size: int = 48) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(size, size, 3), dtype=np.uint8)


async def test_act_in_every_image_form(robot: AsyncExpresClient, policy: EmbeddedPolicy) -> None:
    answer = await robot.act(INSTRUCTION, frame())
    assert answer.chunk_size == policy.chunk_size and np.asarray(answer.actions).shape == (
        policy.chunk_size,
        7,
    )
    assert answer.adapter_id is None and answer.timing.total_ms > 0

    robot.wire_format = "raw"
    raw = await robot.act(INSTRUCTION, frame())
    np.testing.assert_allclose(raw.actions, answer.actions, atol=1e-6)  # PNG is lossless

    buffer = io.BytesIO()
    Image.fromarray(frame()).save(buffer, format="PNG")
    from_file = await robot.act(INSTRUCTION, buffer.getvalue())
    np.testing.assert_allclose(from_file.actions, answer.actions, atol=1e-6)


async def test_bad_images(robot: AsyncExpresClient) -> None:
    with pytest.raises(ValidationFailed) as caught:
        await robot.act(INSTRUCTION, b"certainly not a png")
    assert caught.value.fields and caught.value.fields[0].startswith("image")
    with pytest.raises(ValueError, match="dtype uint8"):
        await robot.act(INSTRUCTION, frame().astype(np.float32))
    with pytest.raises(ValueError, match=r"shape \(H, W, 3\)"):
        await robot.act(INSTRUCTION, frame()[:, :, 0])


async def test_openvla_contract(robot: AsyncExpresClient) -> None:
    action = await robot.act_openvla(frame(), INSTRUCTION)
    assert action.shape == (7,) and action.dtype == np.float32
    again = await robot.act_openvla(frame(), INSTRUCTION, double_encode=True)
    np.testing.assert_allclose(again, action, atol=1e-6)
    with pytest.raises(ValidationFailed, match="dtype uint8"):
        await robot.act_openvla(frame().astype(np.float32), INSTRUCTION)


async def test_episode_outcome(robot: AsyncExpresClient) -> None:
    for step in (0, 2):
        await robot.act(INSTRUCTION, frame(step), episode_id="ep-1", step_index=step)
    executed = np.zeros((5, 7))
    with pytest.raises(ValidationError):  # a label is a boolean, checked before anything is sent
        await robot.report_outcome("ep-1", success="no", executed_actions=executed, task="mug")  # type: ignore[arg-type]
    # numpy's bool is one (environments' `info["success"]` often is)
    outcome = await robot.report_outcome(
        "ep-1", success=np.bool_(False), executed_actions=executed, task="mug"
    )
    assert outcome.buffer == "failure" and len(outcome.experience_ids) == 2 and outcome.skipped_steps == []
    with pytest.raises(Conflict, match="already reported"):
        await robot.report_outcome("ep-1", success=True, executed_actions=executed, task="mug")
    with pytest.raises(NotFound):
        await robot.report_outcome("never-seen", success=True, executed_actions=executed, task="mug")


async def test_demonstration(robot: AsyncExpresClient) -> None:
    answer = await robot.post_demonstration(
        instruction=INSTRUCTION, task="mug", frames=[frame(i) for i in range(3)], actions=np.zeros((5, 7)),
        step_indices=[0, 2, 4], episode_id="demo-1",
    )  # fmt: skip
    assert answer.episode_id == "demo-1" and len(answer.experience_ids) == 3
    with pytest.raises(ValidationFailed) as caught:
        await robot.post_demonstration(
            instruction=INSTRUCTION, task="mug", frames=[frame(), b"broken"], actions=np.zeros((5, 7))
        )
    assert caught.value.fields[0].startswith("frames.1")


async def test_adaptations_and_adapters(robot: AsyncExpresClient) -> None:
    job = await robot.create_adaptation(method="no_replay", overrides={"epochs": 1}, activate=False)
    assert job.state == "queued" and job.method == "no_replay"
    assert (await robot.get_adaptation(job.id)).id == job.id
    assert [j.id for j in (await robot.list_adaptations()).items] == [job.id]
    assert (await robot.adaptation_trigger()).enabled is False
    with pytest.raises(WaitTimeout, match="still queued") as caught:
        await robot.wait_for_adaptation(job.id, timeout=0.2, poll_s=0.05)  # no trainer is running
    assert caught.value.last is not None
    assert (await robot.cancel_adaptation(job.id)).state == "cancelled"
    assert (await robot.wait_for_adaptation(job.id, timeout=5)).state == "cancelled"
    with pytest.raises(NotFound):
        await robot.get_adaptation("no-such-job")

    listing = await robot.list_adapters()
    assert listing.items == [] and listing.active_adapter_id is None
    assert (await robot.deactivate_adapter()).active_adapter_id is None
    with pytest.raises(NotFound):
        await robot.activate_adapter("no-such-adapter")
    assert (await robot.healthz()).service == "inference"
    assert (await robot.readyz()).ready


def test_sync_client(tmp_path: Path, policy: EmbeddedPolicy) -> None:
    with running_services_sync(tmp_path, policy, api_key="k3y") as app_client:
        http = in_process_client(app_client)
        with pytest.raises(Unauthorized):
            ExpresClient(http_client=http).act(INSTRUCTION, frame())
        robot = ExpresClient(http_client=http, api_key="k3y")
        chunk = robot.act(INSTRUCTION, frame(), episode_id="ep-s", step_index=0)
        assert chunk.episode_id == "ep-s"
        outcome = robot.report_outcome("ep-s", success=True, executed_actions=chunk.actions, task="mug")
        assert outcome.buffer == "success" and len(outcome.experience_ids) == 1
        assert robot.act_openvla(frame(), INSTRUCTION).shape == (7,)
        demo = robot.post_demonstration(
            instruction=INSTRUCTION, task="mug", frames=[frame()], actions=np.zeros((2, 7))
        )
        assert len(demo.experience_ids) == 1
        job = robot.create_adaptation()
        assert robot.cancel_adaptation(job.id).state == "cancelled"
        assert robot.wait_for_adaptation(job.id, timeout=1).state == "cancelled"
        assert robot.list_adapters().active_adapter_id is None
        assert robot.deactivate_adapter().active_adapter_id is None
        assert robot.readyz().ready and robot.healthz().status == "ok"
