"""Settings of the memory service (`EXPRES_*` environment variables)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator

from expres.schemas import defaults
from expres.schemas.memory import DEFAULT_EMBEDDING_DIM
from expres.services.common.settings import ServiceSettings
from expres.services.memory.index import BINARY_RERANK, SQ8_RERANK

MEMORY_PORT = defaults.MEMORY_PORT
DB_FILE_NAME = "memory.sqlite3"  # in memory_dir, when database_url is unset


MIN_PROVISIONED_KEY_LENGTH = 32


class MemorySettings(ServiceSettings):
    port: int = Field(
        default=MEMORY_PORT, ge=1, le=65535, description="Port `expres serve memory` listens on."
    )
    embedding_dim: int = Field(
        default=DEFAULT_EMBEDDING_DIM,
        ge=2,
        le=65536,
        description="Embedding dimension; fixed once a store exists.",
    )
    encoder_id: str | None = Field(
        default=None, description="Accept only this encoder's embeddings; unset: the first insert fixes it."
    )
    embedding_dtype: Literal["float32", "float16"] = Field(
        default="float32", description="Storage precision of embeddings in SQLite (search is always float32)."
    )
    success_capacity: int = Field(
        default=50, ge=1, le=10_000_000, description="N_s, success buffer capacity (paper: 50)."
    )
    failure_capacity: int = Field(
        default=50, ge=1, le=10_000_000, description="N_f, failure buffer capacity (paper: 50)."
    )
    decay_lambda: float = Field(
        default=0.1, ge=0, description="lambda of w_i = exp(-lambda * dt_cycles) (paper: 0.1)."
    )
    archive_retention: int | None = Field(
        default=None,
        ge=0,
        description="Keep at most this many archived experiences (oldest purged); unset: keep all.",
    )
    database_url: str | None = Field(
        default=None,
        # psycopg (3) is the driver the `postgres` extra installs: `postgresql://` would mean psycopg2.
        pattern=r"^(sqlite:///.+|postgresql\+psycopg://.+)$",
        description=(
            "SQLAlchemy URL of the memory's database. Unset: the SQLite file in EXPRES_DATA_DIR (one "
            "machine). `postgresql+psycopg://user:pass@host/db`: a database several replicas share."
        ),
    )
    service_keys: dict[str, SecretStr] = Field(
        default_factory=dict,
        description="Keys of the role `service` to hold at start-up, by name (JSON), for a deployment "
        'that hands each service its key in its environment (compose): `{"inference": KEY, ...}`; a '
        "name's key that changed replaces the old one, which is revoked. Keys: 32 characters or more.",
    )
    replication_poll_s: float = Field(
        default=1.0,
        gt=0,
        le=60,
        description="PostgreSQL replicas: catch up on the change feed at least this often (NOTIFY wakes sooner).",
    )
    sqlite_synchronous: Literal["FULL", "NORMAL", "EXTRA"] = Field(
        default="FULL",
        description="SQLite `synchronous`; FULL makes every acknowledged write survive power loss.",
    )
    index_kind: Literal["exact", "ivf", "sq8", "binary"] = Field(
        default="exact",
        description="`exact`: brute-force inner product; `ivf`: FAISS IVF-Flat for large buffers; `sq8`: "
        "an 8-bit scalar-quantised scan for a short list, re-ranked exactly (a quarter of the bytes read); "
        "`binary`: the same with 1-bit codes of the centred embeddings (1/32 of the bytes).",
    )
    sq8_rerank: int = Field(
        default=SQ8_RERANK, ge=1, le=10_000, description="`sq8`: candidates per query re-ranked in float32."
    )
    binary_rerank: int = Field(
        default=BINARY_RERANK,
        ge=1,
        le=10_000,
        description="`binary`: candidates per query re-ranked in float32 (raise it for buffers of 10^5 "
        "and more, whose near neighbours are denser).",
    )
    ivf_nlist: int = Field(
        default=1024, ge=1, description="IVF cells (trained once a buffer holds 40 per cell)."
    )
    ivf_nprobe: int = Field(
        default=32, ge=1, description="IVF cells visited per query (recall/latency trade-off)."
    )
    max_adapter_bytes: int = Field(
        default=512 * 1024 * 1024,
        ge=1024,
        description="Body-size limit of adapter uploads (other routes: max_request_bytes).",
    )
    max_experience_bytes: int = Field(
        default=128 * 1024 * 1024,
        ge=1024,
        description="Body-size limit of experience inserts: one episode or demonstration is one insert, "
        "and with its frames kept (about 49 kB an experience as JSON) 2,000 steps take about 100 MB.",
    )
    job_max_attempts: int = Field(
        default=3, ge=1, description="Claims (lease expiries) tolerated before a job fails."
    )

    @property
    def memory_dir(self) -> Path:
        return self.data_dir / "memory"

    @property
    def store_url(self) -> str:
        """`database_url`, or the SQLite file of the data directory when it is unset."""
        if self.database_url is not None:
            return self.database_url
        return f"sqlite:///{self.memory_dir / DB_FILE_NAME}"

    @field_validator("service_keys")
    @classmethod
    def _keys_long_enough(cls, keys: dict[str, SecretStr]) -> dict[str, SecretStr]:
        for name, key in keys.items():
            if len(key.get_secret_value()) < MIN_PROVISIONED_KEY_LENGTH:
                raise ValueError(
                    f"service_keys[{name!r}] is shorter than {MIN_PROVISIONED_KEY_LENGTH} characters"
                )
        return keys
