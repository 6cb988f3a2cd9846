"""Settings of the trainer worker (`EXPRES_*` environment variables)."""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any

from pydantic import Field, model_validator

from expres.schemas import defaults
from expres.services.common.settings import MemoryCallerSettings

TRAINER_PORT = defaults.TRAINER_PORT


def _default_worker_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


class TrainerSettings(MemoryCallerSettings):
    port: int = Field(TRAINER_PORT, ge=1, le=65535, description="Port of the worker's health server.")
    # Longer than the inference service's: a job's batches and adapter uploads are large calls.
    memory_timeout_s: float = Field(30.0, gt=0, description="Timeout of each call to the memory service.")
    worker_id: str = Field(
        default_factory=_default_worker_id,
        min_length=1,
        max_length=200,
        description="Name of this worker in job leases; default: hostname and process id.",
    )
    lease_s: float = Field(60.0, gt=0, le=3600, description="Job lease; renewed by every heartbeat.")
    heartbeat_s: float = Field(10.0, gt=0, description="Heartbeat interval; must be well under the lease.")
    poll_s: float = Field(2.0, gt=0, description="Wait between claims while the queue is empty.")
    adaptation_overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="Deployment-wide hyper-parameter overrides (JSON); each job's own overrides win.",
    )

    @model_validator(mode="after")
    def _heartbeat_within_lease(self) -> TrainerSettings:
        if self.heartbeat_s >= self.lease_s / 2:
            raise ValueError(
                f"heartbeat_s ({self.heartbeat_s}) must be under half of lease_s ({self.lease_s}), "
                "or one late heartbeat loses the job"
            )
        return self

    @property
    def trainer_dir(self) -> Path:
        return self.data_dir / "trainer"
