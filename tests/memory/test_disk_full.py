"""A full data directory: writes answer 507 with a clear message, nothing stored before is damaged, and
writes succeed again once space returns. SQLite's page limit gives the same SQLITE_FULL error a full
disk gives, without a loop mount."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event

from expres.services.memory.config import MemorySettings
from expres.services.memory.main import create_app
from tests.support.memory import DIM, experience_payload


def _items(rng: np.random.Generator, episode: str, count: int) -> dict:
    return {
        "items": [
            experience_payload(rng.normal(size=DIM).tolist(), episode_id=episode, step_index=4 * i)
            for i in range(count)
        ]
    }


@pytest.mark.sqlite_only  # SQLite's page limit stands in for the full disk
def test_a_full_disk_answers_507_and_loses_nothing(tmp_path):
    settings = MemorySettings(data_dir=tmp_path, embedding_dim=DIM, success_capacity=10_000)
    rng = np.random.default_rng(0)
    with TestClient(create_app(settings)) as client:
        assert client.post("/v1/experiences", json=_items(rng, "before", 5)).status_code == 201
        engine = client.app.state.store.engine
        limit = {"pages": None}

        @event.listens_for(engine, "connect")
        def _cap(connection, _record) -> None:  # every new connection sees the "disk" as full
            if limit["pages"] is not None:
                connection.execute(f"PRAGMA max_page_count = {limit['pages']}")

        with engine.connect() as connection:
            limit["pages"] = connection.exec_driver_sql("PRAGMA page_count").scalar()
        engine.dispose()
        full = client.post("/v1/experiences", json=_items(rng, "during", 200))
        assert full.status_code == 507, full.text
        assert "full" in full.json()["detail"] and full.json()["request_id"]
        stored = client.get("/v1/experiences", params={"episode_id": "before"}).json()["items"]
        assert len(stored) == 5  # intact
        assert client.get("/v1/experiences", params={"episode_id": "during"}).json()["items"] == []
        assert client.get("/readyz").status_code == 200
        assert client.app.state.store.verify() == {}  # the indexes hold what SQLite holds

        limit["pages"] = None  # space returns
        engine.dispose()
        assert client.post("/v1/experiences", json=_items(rng, "after", 200)).status_code == 201
        assert client.get("/v1/stats").json()["total"] == 205
