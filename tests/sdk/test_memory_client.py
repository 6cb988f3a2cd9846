"""`MemoryClient` against the real memory app (FastAPI's TestClient is an httpx.Client): every
endpoint's happy path, and the server's errors arriving as the SDK's exceptions with their detail."""

from __future__ import annotations

import hashlib
import json
import struct
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from expres.clients.sdk import (
    AsyncMemoryClient,
    Conflict,
    MemoryClient,
    NotFound,
    PayloadTooLarge,
    Unauthorized,
    ValidationFailed,
)
from expres.clients.sdk.images import encoder_frame, frame_array
from expres.clients.sdk.testing import in_process_client
from expres.schemas.jobs import JobProgress
from expres.schemas.memory import BatchRequest
from tests.support.memory import ENCODER, SMALL_DIM, experience, memory_app, write_adapter


@pytest.fixture
def memory(tmp_path: Path) -> Iterator[MemoryClient]:
    with (
        TestClient(memory_app(tmp_path, embedding_dim=SMALL_DIM)) as app,
        MemoryClient(http_client=in_process_client(app)) as client,
    ):
        yield client


def test_experiences_round_trip(memory: MemoryClient) -> None:
    items = [experience(np.array([1.0, 0, 0, 0]), step=0), experience([0, 2.0, 0, 0], success=False, step=1)]
    inserted = memory.insert_experiences(items)
    assert len(inserted.ids) == 2 and inserted.archived_ids == []

    stored = memory.get_experience(inserted.ids[1], include_embedding=True)
    assert stored.placement == "failure" and stored.episode_id == "ep-1"
    assert stored.embedding == pytest.approx([0.0, 1.0, 0.0, 0.0])  # unit norm on ingest
    np.testing.assert_allclose(stored.action_chunk, np.full((2, 7), 0.2))
    assert memory.get_experience(inserted.ids[0]).embedding is None

    page = memory.list_experiences(success=True)
    assert [item.id for item in page.items] == [inserted.ids[0]] and page.total == 1


def test_frames_round_trip(memory: MemoryClient) -> None:
    pixels = np.random.default_rng(0).integers(0, 256, size=(80, 80, 3), dtype=np.uint8)
    ids = memory.insert_experiences(
        [
            experience([1.0, 0, 0, 0], step=0) | {"frame": encoder_frame(pixels)},
            experience([0, 1.0, 0, 0], step=1),
        ]
    ).ids
    answer = memory.frames([ids[1], ids[0], 12345])
    assert [stored.id for stored in answer.frames] == [ids[0]] and answer.missing == [ids[1], 12345]
    np.testing.assert_array_equal(frame_array(answer.frames[0].frame), pixels)
    assert memory.stats().frames == 1
    with pytest.raises(ValidationError):  # 1 to 64 ids, refused before sending
        memory.frames([])
    memory.delete_experience(ids[0])
    assert memory.frames(ids[:1]).missing == ids[:1]


def test_the_largest_frames_answer_is_read_whole(memory: MemoryClient) -> None:
    """64 frames of 256x256: about 17 MB of JSON, which the client takes as any other answer."""
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, size=(256, 256, 3), dtype=np.uint8) for _ in range(64)]
    items = [experience([1.0, 0, 0, 0], step=i) | {"frame": encoder_frame(f)} for i, f in enumerate(frames)]
    ids = memory.insert_experiences(items).ids
    answer = memory.frames(ids)
    assert [stored.id for stored in answer.frames] == ids
    np.testing.assert_array_equal(frame_array(answer.frames[-1].frame), frames[-1])


def test_iter_experiences_follows_the_cursors(memory: MemoryClient) -> None:
    ids = memory.insert_experiences([experience([1.0, i, 0, 0], step=i) for i in range(5)]).ids
    first = memory.list_experiences(limit=2)
    assert first.next_cursor is not None and len(first.items) == 2
    assert [item.id for item in memory.iter_experiences(limit=2)] == ids


def test_deletes(memory: MemoryClient) -> None:
    ids = memory.insert_experiences(
        [
            experience([1.0, 0, 0, 0], episode="a"),
            experience([1.0, 1, 0, 0], episode="b", step=1),
            experience([1.0, 2, 0, 0], episode="b", step=2),
        ]
    ).ids
    assert memory.delete_experience(ids[0]).deleted == 1
    assert memory.delete_episode("b").deleted == 2
    assert memory.list_experiences().total == 0
    with pytest.raises(NotFound, match=f"experience {ids[0]} not found"):
        memory.delete_experience(ids[0])


def test_retrieve_and_batches(memory: MemoryClient) -> None:
    memory.insert_experiences(
        [experience([1.0, 0.1 * i, 0, 0], step=i) for i in range(6)]
        + [experience([0, 0, 1.0, 0.1 * i], success=False, episode="f", step=i) for i in range(4)]
    )
    answer = memory.retrieve(queries=np.array([[1.0, 0, 0, 0]]), encoder_id=ENCODER, k=3)
    hits = answer.results[0].success
    assert hits is not None and hits.k == 3 and hits.size == 6
    assert hits.hits[0].step_index == 0 and hits.hits[0].similarity == pytest.approx(1.0)
    assert sum(hit.probability for hit in hits.hits) == pytest.approx(1.0)

    anchor = {**experience([1.0, 0, 0, 0], episode="new"), "action_chunk": [[0.0] * 7]}
    anchor.pop("encoder_id")
    request = BatchRequest.model_validate(
        {"encoder_id": ENCODER, "anchors": [anchor], "n_success": 2, "n_failure": 1, "seed": 7}
    )
    first, again = memory.batches(request), memory.batches(request)
    batch = first.batches[0]
    assert len(batch.successes) == 2 and len(batch.failures) == 1 and batch.anchor is None
    assert first.seed == 7 and first == again  # deterministic given the seed


def test_cycles_stats_and_health(memory: MemoryClient) -> None:
    assert memory.current_cycle().cycle == 0
    assert memory.advance_cycle().cycle == 1
    assert memory.advance_cycle(expected_cycle=1).cycle == 2
    with pytest.raises(Conflict) as caught:
        memory.advance_cycle(expected_cycle=1)
    assert caught.value.status_code == 409 and caught.value.request_id

    memory.insert_experiences([experience([1.0, 0, 0, 0])])
    stats = memory.stats()
    assert stats.cycle == 2 and stats.embedding_dim == 4 and stats.buffers["success"].count == 1
    assert memory.healthz().service == "memory"
    ready = memory.readyz()
    assert ready.ready and ready.checks == {"store": "ok"}


def test_not_found_carries_the_server_detail(memory: MemoryClient) -> None:
    with pytest.raises(NotFound) as caught:
        memory.get_experience(12345)
    assert caught.value.status_code == 404
    assert "12345" in caught.value.detail and "not found" in caught.value.detail
    request_id = caught.value.request_id
    assert request_id and request_id in str(caught.value) and "GET" in str(caught.value)
    with pytest.raises(NotFound, match="job 'nope' not found"):
        memory.get_job("nope")


def test_a_server_side_validation_error_names_the_field(memory: MemoryClient) -> None:
    with pytest.raises(ValidationFailed) as caught:
        memory.insert_experiences([experience([1.0, 0, 0, 0]), experience([1.0, 0, 0])])
    assert caught.value.fields == ["items.1.embedding"]
    assert "items.1.embedding" in str(caught.value)
    with pytest.raises(ValidationFailed) as caught:
        memory.list_experiences(limit=5000)
    assert caught.value.fields == ["query.limit"]
    assert memory.list_experiences().total == 0  # nothing of the refused batch was stored


def test_the_client_refuses_malformed_requests_before_sending(memory: MemoryClient) -> None:
    bad = experience([1.0, 0, 0, 0])
    bad["action_chunk"] = [[0.0] * 6]
    with pytest.raises(ValidationError, match="expected 7"):
        memory.insert_experiences([bad])
    with pytest.raises(ValidationError, match="queris"):
        memory.retrieve(queris=[[1.0, 0, 0, 0]], encoder_id=ENCODER)


def test_jobs_lifecycle(memory: MemoryClient) -> None:
    assert memory.claim_job("w1") is None
    job = memory.create_job(spec={"method": "no_replay"}, exclusive=True)
    assert job.state == "queued" and job.spec.method == "no_replay"
    with pytest.raises(Conflict, match="already queued or running"):
        memory.create_job(exclusive=True)

    claimed = memory.claim_job("w1", lease_s=30)
    assert claimed is not None and claimed.id == job.id and claimed.worker_id == "w1"
    beat = memory.heartbeat(job.id, "w1", progress=JobProgress(step=3, total=10), metrics={"loss": 0.5})
    assert beat.stop is False and beat.state == "running"
    assert memory.get_job(job.id).progress.step == 3
    with pytest.raises(Conflict, match="does not hold the lease"):
        memory.complete_job(job.id, "w2")
    done = memory.complete_job(job.id, "w1", result={"adapter_id": "a1"}, metrics={"loss": 0.25})
    assert done.state == "succeeded" and done.result == {"adapter_id": "a1"} and done.metrics["loss"] == 0.25

    second = memory.create_job()
    assert memory.claim_job("w2") is not None
    assert memory.fail_job(second.id, "w2", "out of memory", retry=True).state == "queued"
    assert memory.cancel_job(second.id).state == "cancelled"
    assert [j.id for j in memory.list_jobs(state="cancelled").items] == [second.id]
    assert memory.list_jobs().total == 2


def test_a_cancelled_job_tells_its_worker_to_stop(memory: MemoryClient) -> None:
    job = memory.create_job()
    memory.claim_job("w1")
    memory.cancel_job(job.id)
    assert memory.heartbeat(job.id, "w1").stop is True


def test_adapters_upload_download_activate(memory: MemoryClient, tmp_path: Path) -> None:
    source = write_adapter(tmp_path / "trained", weights=b"\x01\x02" * 100)
    metadata = {
        "base_checkpoint_id": "base-1",
        "encoder_id": ENCODER,
        "method": "full",
        "metrics": {"gate": 0.9},
    }
    adapter = memory.upload_adapter(source, metadata)
    assert {f.name for f in adapter.files} == {"adapter_config.json", "adapter_model.safetensors"}
    assert [a.id for a in memory.list_adapters()] == [adapter.id]
    assert memory.get_adapter(adapter.id).metrics == {"gate": 0.9}

    target = memory.download_adapter(adapter.id, tmp_path / "downloaded")
    for name in ("adapter_config.json", "adapter_model.safetensors"):
        assert (target / name).read_bytes() == (source / name).read_bytes()
    assert not list(target.glob(".*partial"))

    assert memory.active_adapter().adapter is None
    active = memory.activate_adapter(adapter.id)
    assert active.adapter is not None and active.adapter.id == adapter.id
    with pytest.raises(Conflict, match="deactivate it before deleting"):
        memory.delete_adapter(adapter.id)
    assert memory.deactivate_adapter().adapter is None
    memory.delete_adapter(adapter.id)
    with pytest.raises(NotFound):
        memory.get_adapter(adapter.id)


def test_an_adapter_with_its_encoder_uploads_and_downloads(memory: MemoryClient, tmp_path: Path) -> None:
    source = write_adapter(tmp_path / "trained")
    encoder = safetensors_of(np.arange(700_000, dtype=np.float16))  # about the 1.4 MB of the frame encoder
    (source / "encoder.safetensors").write_bytes(encoder)
    adapter = memory.upload_adapter(source, {"base_checkpoint_id": "base-1", "encoder_id": ENCODER})
    files = {f.name: f.size_bytes for f in adapter.files}
    assert files["encoder.safetensors"] == len(encoder) > 1_400_000
    target = memory.download_adapter(adapter.id, tmp_path / "downloaded")
    assert (target / "encoder.safetensors").read_bytes() == encoder
    (source / "encoder.pt").write_bytes(b"pickle")  # weights a loader could execute: never an adapter's
    with pytest.raises(ValidationFailed) as refused:
        memory.upload_adapter(source, {"base_checkpoint_id": "base-1", "encoder_id": ENCODER})
    assert refused.value.fields == ["files.encoder.pt"]


def safetensors_of(values: np.ndarray) -> bytes:
    header = json.dumps(
        {"w": {"dtype": "F16", "shape": list(values.shape), "data_offsets": [0, values.nbytes]}}
    )
    return struct.pack("<Q", len(header)) + header.encode() + values.tobytes()


def test_an_adapter_directory_without_the_peft_files_is_refused_locally(
    memory: MemoryClient, tmp_path: Path
) -> None:
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "adapter_config.json").write_text("{}")
    with pytest.raises(ValueError, match="lacks adapter_model.safetensors"):
        memory.upload_adapter(tmp_path / "half", {"base_checkpoint_id": "b", "encoder_id": ENCODER})


def test_a_corrupt_download_is_not_left_in_place(memory: MemoryClient, tmp_path: Path) -> None:
    adapter = memory.upload_adapter(
        write_adapter(tmp_path / "a"), {"base_checkpoint_id": "b", "encoder_id": ENCODER}
    )
    registry_file = next(tmp_path.glob(f"memory/adapters/{adapter.id}/adapter_model.safetensors"))
    registry_file.write_bytes(registry_file.read_bytes() + b"tampered")
    with pytest.raises(OSError, match="corrupt"):
        memory.download_adapter(adapter.id, tmp_path / "out")
    assert not (tmp_path / "out" / "adapter_model.safetensors").exists()
    expected = next(f for f in adapter.files if f.name == "adapter_model.safetensors")
    assert expected.sha256 != hashlib.sha256(registry_file.read_bytes()).hexdigest()


def test_api_key(tmp_path: Path) -> None:
    with TestClient(memory_app(tmp_path, embedding_dim=SMALL_DIM, api_key="s3cret")) as app:
        http = in_process_client(app)
        with pytest.raises(Unauthorized, match="missing bearer token"):
            MemoryClient(http_client=http).stats()
        with pytest.raises(Unauthorized, match="invalid or revoked bearer token"):
            MemoryClient(http_client=http, api_key="wrong").stats()
        assert MemoryClient(http_client=http, api_key="s3cret").stats().total == 0
        assert MemoryClient(http_client=http).healthz().status == "ok"  # health stays open


def test_an_oversized_body_is_payload_too_large(tmp_path: Path) -> None:
    with TestClient(
        memory_app(tmp_path, embedding_dim=SMALL_DIM, max_request_bytes=4096, max_experience_bytes=4096)
    ) as app:
        memory = MemoryClient(http_client=in_process_client(app))
        with pytest.raises(PayloadTooLarge, match="4096"):
            memory.insert_experiences([experience([1.0, 0, 0, 0], step=i) for i in range(50)])


def test_a_client_of_another_http_library_is_refused_with_a_hint(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match="in_process_client"):
        MemoryClient(http_client=object())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="must be an httpx.AsyncClient"):
        AsyncMemoryClient(http_client=httpx.Client())  # type: ignore[arg-type]
