"""Several memory replicas on one PostgreSQL database: what one replica acknowledges, every
replica retrieves; the FIFO buffers, the cycle counter, the job queue and the adapter registry stay
correct with writers in several processes' worth of stores; a replica restarted mid-load catches up.

Each replica here is a whole memory app (its own engine, indexes and change feed) in this process, as
in `expres serve memory` run twice against one EXPRES_DATABASE_URL; the database is a fresh one of the
session's throw-away cluster."""

from __future__ import annotations

import base64
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack

import numpy as np
import pytest
from fastapi.testclient import TestClient

from expres.schemas.jobs import JobCreate
from expres.services.memory.config import MemorySettings
from expres.services.memory.jobs import JobQueue
from expres.services.memory.main import create_app
from expres.services.memory.store import ExperienceStore
from tests.support.memory import DIM, ENCODER, basis, experience_payload, peft_files
from tests.support.waiting import wait_for

SPEC = {"spec": {"episode_ids": ["ep-0"]}}


POLL_S = 0.01  # the replicas' feeds deliver in milliseconds: look often


@pytest.fixture
def database(new_postgres_database: Callable[[], str]) -> str:
    return new_postgres_database()


@pytest.fixture
def replicas(database: str, tmp_path) -> Iterator[Callable[..., TestClient]]:
    """`replica(**settings)` starts one more memory app on the shared database."""
    with ExitStack() as stack:

        def start(**settings: object) -> TestClient:
            values = {
                "data_dir": tmp_path,  # shared, as a volume: the adapter files
                "database_url": database,
                "embedding_dim": DIM,
                "replication_poll_s": 0.2,
                **settings,
            }
            return stack.enter_context(TestClient(create_app(MemorySettings(**values))))

        yield start


def post(client: TestClient, episode: str, vectors: list[list[float]], **fields: object) -> list[int]:
    items = [
        experience_payload(vector, episode_id=episode, step_index=step, **fields)
        for step, vector in enumerate(vectors)
    ]
    answer = client.post("/v1/experiences", json={"items": items})
    assert answer.status_code == 201, answer.text
    return answer.json()["ids"]


def retrieved_ids(client: TestClient, query: list[float], buffer: str = "success") -> list[int]:
    answer = client.post(
        "/v1/retrieve", json={"queries": [query], "encoder_id": ENCODER, "k": 1000, "buffers": [buffer]}
    )
    assert answer.status_code == 200, answer.text
    return [hit["id"] for hit in answer.json()["results"][0][buffer]["hits"]]


def store_of(client: TestClient) -> ExperienceStore:
    return client.app.state.store


def test_a_write_through_one_replica_is_retrieved_through_the_other(replicas):
    first, second = replicas(), replicas()
    (written,) = post(first, "ep-a", [basis(3)])
    start = time.monotonic()
    wait_for(lambda: written in retrieved_ids(second, basis(3)), poll=POLL_S)
    delay = time.monotonic() - start
    assert retrieved_ids(second, basis(3))[0] == written  # the best hit, similarity 1
    assert delay < 5.0  # NOTIFY-driven; the 0.2 s poll is only the safety net
    # Deletion travels the same way.
    assert first.delete(f"/v1/experiences/{written}").status_code == 200
    wait_for(lambda: written not in retrieved_ids(second, basis(3)), poll=POLL_S)
    assert store_of(second).verify() == {}


def test_fifo_capacity_holds_across_replicas_writing_at_once(replicas):
    """Each replica's FIFO count reads every replica's committed rows (one advisory lock per write)."""
    first, second = replicas(success_capacity=20), replicas(success_capacity=20)
    rng = np.random.default_rng(0)

    def write(client: TestClient, name: str) -> None:
        for episode in range(15):
            post(client, f"{name}-{episode}", rng.normal(size=(2, DIM)).tolist())

    writers = ((first, "a"), (second, "b"), (first, "c"), (second, "d"))
    threads = [threading.Thread(target=write, args=(client, name)) for client, name in writers]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    live = first.get("/v1/experiences", params={"placement": "success", "limit": 1000}).json()
    assert live["total"] == 20  # 120 written, 100 archived, oldest first
    for client in (first, second):
        store = store_of(client)
        store.catch_up()
        assert store.verify() == {}
        assert store.buffer_size("success") == 20


def test_the_cycle_counter_is_shared(replicas):
    first, second = replicas(), replicas()
    assert first.post("/v1/cycles", json={"expected_cycle": 0}).json()["cycle"] == 1
    # The other replica's stale in-memory counter is refreshed under the write lock.
    refused = second.post("/v1/cycles", json={"expected_cycle": 0})
    assert refused.status_code == 409
    assert "counter is at 1" in refused.json()["detail"]
    stored = second.post(
        "/v1/experiences", json={"items": [experience_payload(basis(0), episode_id="after")]}
    ).json()
    assert stored["cycle"] == 1


def test_an_episode_is_written_once_across_replicas(replicas):
    first, second = replicas(), replicas()
    body = {"items": [experience_payload(basis(1), episode_id="once")], "new_episodes": True}
    answers = []

    def write(client: TestClient) -> None:
        answers.append(client.post("/v1/experiences", json=body).status_code)

    threads = [threading.Thread(target=write, args=(client,)) for client in (first, second)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(answers) == [201, 409]


def test_a_replica_restarted_mid_load_catches_up_with_nothing_missing(replicas, database, tmp_path):
    writer = replicas(success_capacity=100_000)  # nothing archived: every acknowledged id stays live
    acknowledged: list[int] = []
    stop = threading.Event()
    rng = np.random.default_rng(1)

    def load() -> None:
        episode = 0
        while not stop.is_set():
            acknowledged.extend(post(writer, f"load-{episode}", rng.normal(size=(3, DIM)).tolist()))
            episode += 1

    thread = threading.Thread(target=load)
    thread.start()
    try:
        settings = MemorySettings(
            data_dir=tmp_path,
            database_url=database,
            embedding_dim=DIM,
            replication_poll_s=0.2,
            success_capacity=100_000,
        )

        def more_writes(count: int = 5) -> None:
            """Until the writer has had `count` more inserts acknowledged: load while a replica serves."""
            seen = len(acknowledged)
            wait_for(lambda: len(acknowledged) >= seen + count, poll=POLL_S)

        for _ in range(3):  # start, serve a while under load, stop: a restart each round
            with TestClient(create_app(settings)) as reader:
                more_writes()
        with TestClient(create_app(settings)) as reader:
            more_writes()
            stop.set()
            thread.join()
            final = set(acknowledged)
            wait_for(lambda: final <= set(store_of(reader).indexes["success"].rows.row_of), poll=POLL_S)
            assert store_of(reader).verify() == {}
            health = reader.get("/readyz").json()
            wait_for(lambda: reader.get("/readyz").json()["checks"]["replication"] == "ok", poll=POLL_S)
            assert health["ready"] is True
    finally:
        stop.set()
        thread.join()
    assert len(acknowledged) > 30  # the load really ran across the restarts


def test_two_trainers_racing_claim_each_job_exactly_once(database):
    """Two queues on two engines (two replicas' worth), four workers, 40 jobs: every job claimed once."""
    from expres.services.memory.db import create_store_engine
    from expres.services.memory.migrations import ensure_schema

    engines = [create_store_engine(database) for _ in range(2)]
    ensure_schema(engines[0], database)
    queues = [JobQueue(engine) for engine in engines]
    try:
        for _ in range(40):
            queues[0].create(JobCreate.model_validate(SPEC))
        claims: dict[str, list[str]] = {}
        lock = threading.Lock()

        def work(worker: str, queue: JobQueue) -> None:
            while (job := queue.claim(worker, lease_s=60)) is not None:
                with lock:
                    claims.setdefault(job.id, []).append(worker)

        threads = [threading.Thread(target=work, args=(f"trainer-{n}", queues[n % 2])) for n in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert len(claims) == 40
        assert all(len(workers) == 1 for workers in claims.values())
        assert len({worker for workers in claims.values() for worker in workers}) > 1  # really raced
    finally:
        for engine in engines:
            engine.dispose()


def test_the_active_adapter_is_the_same_on_every_replica(replicas):
    first, second = replicas(), replicas()
    body = {
        "metadata": {"job_id": "j1", "base_checkpoint_id": "b", "encoder_id": ENCODER},
        "files": {name: base64.b64encode(content).decode() for name, content in peft_files().items()},
    }
    created = first.post("/v1/adapters", json=body)
    assert created.status_code == 201, created.text
    adapter_id = created.json()["id"]
    assert second.post(f"/v1/adapters/{adapter_id}/activate").status_code == 200
    assert first.get("/v1/adapters/active").json()["adapter"]["id"] == adapter_id
    # Files are on the replicas' shared directory: the other replica serves them.
    download = second.get(f"/v1/adapters/{adapter_id}/files/adapter_model.safetensors")
    assert download.content == peft_files()["adapter_model.safetensors"]
    # A second adapter of the same job is refused through the other replica too.
    assert second.post("/v1/adapters", json=body).status_code == 409
    assert first.delete(f"/v1/adapters/{adapter_id}").status_code == 409  # active: refused
    assert first.post("/v1/adapters/deactivate").status_code == 200
    assert second.get("/v1/adapters/active").json()["adapter"] is None


@pytest.mark.parametrize("write", ["insert", "delete", "advance_cycle"])
def test_every_write_waits_for_another_replicas_open_write(replicas, database, write):
    """The mechanism behind the FIFO, cycle and episode guarantees: a replica's write transaction holds
    the store-wide advisory lock, and every write of every other replica waits for it to commit."""
    from sqlalchemy import create_engine

    from expres.services.memory.db import WRITE_LOCK, lock_transaction

    client = replicas()
    (written,) = post(client, "first", [basis(0)])
    calls = {
        "insert": lambda: post(client, "second", [basis(1)]),
        "delete": lambda: client.delete(f"/v1/experiences/{written}"),
        "advance_cycle": lambda: client.post("/v1/cycles", json={}),
    }
    other_replica = create_engine(database)
    done = threading.Event()
    try:
        with other_replica.begin() as connection:
            lock_transaction(connection, WRITE_LOCK)  # another replica, mid-write
            thread = threading.Thread(target=lambda: (calls[write](), done.set()))
            thread.start()
            assert not done.wait(0.5)  # blocked behind the other replica's transaction
        assert done.wait(10)  # and through once it committed
        thread.join()
    finally:
        other_replica.dispose()


def test_a_lagging_replica_drops_hits_deleted_elsewhere_instead_of_failing(replicas):
    """Replica B still indexes an experience replica A deleted (its feed is stopped here, as if the
    notification were lost): B's retrieval and batches leave the hit out, they never answer 404."""
    first, second = replicas(), replicas()
    kept, doomed = post(first, "ep-kept", [basis(0)]), post(first, "ep-doomed", [basis(1)])
    wait_for(lambda: set(kept + doomed) <= set(retrieved_ids(second, basis(0))), poll=POLL_S)
    second.app.state.change_feed.stop()
    assert first.delete(f"/v1/experiences/{doomed[0]}").status_code == 200
    assert doomed[0] in store_of(second).indexes["success"].rows.row_of  # B has not caught up
    # Ids only: answered from B's index, the stale hit included (it is the lag, not an error).
    query = {"queries": [basis(0)], "encoder_id": ENCODER, "k": 10}
    answer = second.post("/v1/retrieve", json=query)
    assert [hit["id"] for hit in answer.json()["results"][0]["success"]["hits"]] == kept + doomed
    # With records: read from the database, where the row is gone: the hit is left out.
    answer = second.post("/v1/retrieve", json={**query, "include_records": True})
    assert answer.status_code == 200, answer.text
    assert [hit["id"] for hit in answer.json()["results"][0]["success"]["hits"]] == kept
    batch = second.post(
        "/v1/batches", json={"anchor_ids": kept, "n_success": 3, "n_failure": 0, "encoder_id": ENCODER}
    )
    assert batch.status_code == 200, batch.text
    successes = batch.json()["batches"][0]["successes"]
    assert doomed[0] not in [s["record"]["id"] for s in successes]


def test_readiness_reports_a_replica_whose_feed_fell_behind(replicas):
    client = replicas()
    assert client.get("/readyz").json()["checks"]["replication"] == "ok"
    client.app.state.change_feed.stop()
    store_of(client).last_catch_up -= 60  # no catch-up for a minute
    answer = client.get("/readyz")
    body = answer.json()
    assert answer.status_code == 200 and body["ready"] is True  # degraded, still serving
    assert body["checks"]["replication"].startswith("degraded: last caught up with the database 6")
    assert body["degraded"] == ["replication"]


def test_the_site_map_and_its_canaries_are_the_same_on_every_replica(replicas):
    first, second = replicas(), replicas()
    files = {name: base64.b64encode(content).decode() for name, content in peft_files().items()}
    ids = {}
    for name, site in (("kitchen-a", "kitchen"), ("kitchen-b", "kitchen"), ("lab-a", "lab")):
        metadata = {"job_id": name, "site": site, "base_checkpoint_id": "b", "encoder_id": ENCODER}
        created = first.post("/v1/adapters", json={"metadata": metadata, "files": files})
        assert created.status_code == 201, created.text
        ids[name] = created.json()["id"]
    assert second.post(f"/v1/adapters/{ids['kitchen-a']}/activate").status_code == 200
    assert first.post(f"/v1/adapters/{ids['lab-a']}/activate").status_code == 200
    rule = {"rule": {"min_episodes": 2, "max_episodes": 4}}
    assert second.post(f"/v1/adapters/{ids['kitchen-b']}/canary", json=rule).status_code == 200
    # Outcomes counted through either replica land in the one canary; a repeat through the other is
    # counted once.
    for index, replica in enumerate((first, second, first, second)):
        adapter_id = ids["kitchen-b"] if index % 2 == 0 else ids["kitchen-a"]
        outcome = {
            "site": "kitchen",
            "episode_id": f"ep-{index}",
            "adapter_id": adapter_id,
            "success": index % 2 == 0,
        }
        assert replica.post("/v1/adapters/canary/outcomes", json=outcome).status_code == 200
        assert (first if replica is second else second).post(
            "/v1/adapters/canary/outcomes", json=outcome
        ).status_code == 200
    for replica in (first, second):
        sites = {s["site"]: s for s in replica.get("/v1/adapters/sites").json()["sites"]}
        assert sites["lab"]["adapter"]["id"] == ids["lab-a"]
        canary = sites["kitchen"]["canary"] or sites["kitchen"]["last_canary"]
        assert canary["candidate"]["episodes"] == 2 and canary["incumbent"]["episodes"] == 2
    assert first.post("/v1/adapters/deactivate", json={"site": "lab"}).status_code == 200
    assert second.get("/v1/adapters/active", params={"site": "lab"}).json()["adapter"] is None


def test_a_key_revoked_through_one_replica_is_refused_by_the_other_within_the_cache_bound(replicas):
    cache_s = 1.0
    settings = {"api_key": "fleet-admin-key-for-the-test", "auth_keys": True, "auth_cache_s": cache_s}
    first, second = replicas(**settings), replicas(**settings)
    admin = {"Authorization": "Bearer fleet-admin-key-for-the-test"}
    created = first.post("/v1/keys", json={"name": "operator-7", "role": "operator"}, headers=admin)
    assert created.status_code == 201, created.text
    operator = {"Authorization": f"Bearer {created.json()['key']}"}
    assert second.get("/v1/experiences", headers=operator).status_code == 200  # issued on one, known to both
    assert first.post("/v1/keys/operator-7/revoke", headers=admin).status_code == 200
    assert first.get("/v1/experiences", headers=operator).status_code == 401
    # The other replica may answer from its cache for auth_cache_s (the cache's TTL is tested with a
    # clock of its own in tests/common/test_auth.py), then refuses too; no wall-clock bound is asserted.
    wait_for(
        lambda: second.get("/v1/experiences", headers=operator).status_code == 401,
        timeout=cache_s + 9.0,
        poll=POLL_S,
    )
