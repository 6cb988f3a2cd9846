"""The SDK over two real memory replicas (processes on one PostgreSQL): kill -9 one of them and the
same client keeps reading and writing through the other, with nothing acknowledged lost."""

from __future__ import annotations

import numpy as np
import pytest

from expres.clients.sdk import MemoryClient
from expres.clients.supervisor import ServiceProcess
from tests.support.memory import ENCODER, SMALL_DIM, experience

pytestmark = [pytest.mark.integration]


def test_a_client_of_two_replicas_survives_losing_one(new_postgres_database, tmp_path):
    env = {
        "EXPRES_DATABASE_URL": new_postgres_database(),
        "EXPRES_DATA_DIR": str(tmp_path / "data"),
        "EXPRES_EMBEDDING_DIM": str(SMALL_DIM),
        "EXPRES_REPLICATION_POLL_S": "0.2",
    }
    replicas = [ServiceProcess("memory", env, log_path=tmp_path / f"memory-{i}.log") for i in range(2)]
    try:
        for replica in replicas:
            replica.start(wait_for="/readyz", timeout_s=120)
        rng = np.random.default_rng(0)
        with MemoryClient([r.url for r in replicas], timeout=10.0, retries=2) as memory:
            stored = memory.insert_experiences(
                [experience(rng.normal(size=SMALL_DIM), episode="before", step=i) for i in range(3)]
            ).ids
            replicas[0].kill()  # kill -9: connections to it are refused from now on
            after = memory.insert_experiences(
                [experience(rng.normal(size=SMALL_DIM), episode="after", step=i) for i in range(3)]
            ).ids
            assert memory.base_url == replicas[1].url
            listed = [e.id for e in memory.iter_experiences()]
            assert listed == stored + after  # nothing acknowledged lost, nothing twice
            hits = memory.retrieve(
                queries=[rng.normal(size=SMALL_DIM)], encoder_id=ENCODER, k=10, buffers=["success"]
            )
            assert len(hits.results[0].success.hits) == 6  # the survivor's index holds both writes
    finally:
        for replica in replicas:
            replica.kill()
