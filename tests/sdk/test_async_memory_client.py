"""`AsyncMemoryClient` against the real memory app through `httpx.ASGITransport` (lifespan run by
hand: the transport does not run it)."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from expres.clients.sdk import AsyncMemoryClient, NotFound, ValidationFailed
from expres.clients.sdk.images import encoder_frame, frame_array
from tests.support.memory import ENCODER, SMALL_DIM, experience, memory_app, write_adapter

pytestmark = pytest.mark.anyio


@pytest.fixture
async def memory(tmp_path: Path) -> AsyncIterator[AsyncMemoryClient]:
    app = memory_app(tmp_path, embedding_dim=SMALL_DIM)
    async with app.router.lifespan_context(app):
        http = httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://memory")
        async with http, AsyncMemoryClient(http_client=http) as client:
            yield client


async def test_async_experiences_retrieval_and_cycles(memory: AsyncMemoryClient) -> None:
    inserted = await memory.insert_experiences(
        [experience(np.array([1.0, 0.1 * i, 0, 0]), step=i) for i in range(3)]
        + [experience([0, 1.0, 0, 0], success=False, episode="f")]
    )
    assert len(inserted.ids) == 4
    assert (await memory.get_experience(inserted.ids[0])).task == "mug"
    assert [e.id async for e in memory.iter_experiences(limit=3)] == inserted.ids
    hits = (await memory.retrieve(queries=[[1.0, 0, 0, 0]], encoder_id=ENCODER, k=2)).results[0]
    assert hits.success is not None and [h.step_index for h in hits.success.hits] == [0, 1]
    batches = await memory.batches(
        encoder_id=ENCODER, anchor_ids=inserted.ids[:1], n_success=1, n_failure=1, seed=3
    )
    assert batches.batches[0].anchor is not None and len(batches.batches[0].failures) == 1
    assert (await memory.advance_cycle(expected_cycle=0)).cycle == 1
    assert (await memory.stats()).total == 4
    assert (await memory.delete_episode("f")).deleted == 1
    assert (await memory.readyz()).ready


async def test_async_frames(memory: AsyncMemoryClient) -> None:
    pixels = np.random.default_rng(1).integers(0, 256, size=(16, 24, 3), dtype=np.uint8)
    ids = (
        await memory.insert_experiences([experience([1.0, 0, 0, 0]) | {"frame": encoder_frame(pixels)}])
    ).ids
    answer = await memory.frames([*ids, 999])
    assert [stored.id for stored in answer.frames] == ids and answer.missing == [999]
    np.testing.assert_array_equal(frame_array(answer.frames[0].frame), pixels)


async def test_async_errors_name_the_field_and_the_id(memory: AsyncMemoryClient) -> None:
    with pytest.raises(ValidationFailed) as caught:
        await memory.insert_experiences([experience([0.0, 0, 0, 0])])
    assert caught.value.fields == ["items.0.embedding"]
    with pytest.raises(NotFound, match="999"):
        await memory.delete_experience(999)


async def test_async_jobs_and_adapters(memory: AsyncMemoryClient, tmp_path: Path) -> None:
    job = await memory.create_job()
    claimed = await memory.claim_job("w")
    assert claimed is not None and claimed.id == job.id
    assert (await memory.heartbeat(job.id, "w", metrics={"step_loss": 1.0})).stop is False
    assert (await memory.complete_job(job.id, "w")).state == "succeeded"
    assert (await memory.list_jobs(state="succeeded")).total == 1

    adapter = await memory.upload_adapter(
        write_adapter(tmp_path / "a"), {"base_checkpoint_id": "b", "encoder_id": ENCODER}
    )
    target = await memory.download_adapter(adapter.id, tmp_path / "b")
    assert (target / "adapter_config.json").read_bytes() == (
        tmp_path / "a" / "adapter_config.json"
    ).read_bytes()
    assert (await memory.activate_adapter(adapter.id)).adapter is not None
    assert (await memory.active_adapter()).adapter is not None
    assert (await memory.deactivate_adapter()).adapter is None
    await memory.delete_adapter(adapter.id)
    assert await memory.list_adapters() == []
    assert (await memory.get_job(job.id)).state == "succeeded"
    await memory.cancel_job((await memory.create_job()).id)
