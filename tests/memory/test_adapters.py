"""The adapter registry: PEFT files validated and stored, metadata, activation persisted."""

from __future__ import annotations

import json
import os
import struct
import time

import pytest

from expres.schemas.jobs import AdapterMetadata
from expres.services.common.exceptions import ConflictError, InvalidInputError, NotFoundError
from expres.services.memory.adapter_registry import ORPHAN_AGE_S, AdapterRegistry
from tests.support.memory import peft_files, safetensors_bytes

METADATA = AdapterMetadata(job_id="job1", base_checkpoint_id="base-v1", encoder_id="enc", metrics={"bc": 0.2})


@pytest.fixture
def registry(tmp_path, make_engine) -> AdapterRegistry:
    return AdapterRegistry(make_engine("db.sqlite3"), tmp_path / "adapters")


def test_upload_lists_and_reads_back_files(registry):
    adapter = registry.create(METADATA, peft_files())
    assert adapter.base_checkpoint_id == "base-v1" and adapter.active is False
    assert {f.name for f in adapter.files} == {"adapter_config.json", "adapter_model.safetensors"}
    assert registry.file_path(adapter.id, "adapter_model.safetensors").read_bytes() == safetensors_bytes()
    assert [a.id for a in registry.list()] == [adapter.id]
    with pytest.raises(NotFoundError):
        registry.file_path(adapter.id, "other.bin")


@pytest.mark.parametrize(
    ("files", "field"),
    [
        ({"adapter_config.json": b"{}"}, "files.adapter_model.safetensors"),
        ({**peft_files(), "adapter_config.json": b"not json"}, "files.adapter_config.json"),
        ({**peft_files(), "adapter_config.json": b"[1]"}, "files.adapter_config.json"),
        ({**peft_files(), "adapter_model.safetensors": b"\x00" * 4}, "files.adapter_model.safetensors"),
        (
            {**peft_files(), "adapter_model.safetensors": struct.pack("<Q", 999) + b"{}"},
            "files.adapter_model.safetensors",
        ),
        ({**peft_files(), "../escape": b"x"}, "files.../escape"),
        ({**peft_files(), "encoder.safetensors": b"\x00" * 4}, "files.encoder.safetensors"),
        ({**peft_files(), "encoder.safetensors": b"{}" * 8}, "files.encoder.safetensors"),
        ({**peft_files(), "encoder.pt": b"pickled"}, "files.encoder.pt"),
    ],
)
def test_invalid_uploads_name_the_file(registry, files, field):
    with pytest.raises(InvalidInputError) as raised:
        registry.create(METADATA, files)
    assert raised.value.field == field
    assert registry.list() == []


def test_an_adapter_that_trains_the_encoder_carries_it(registry):
    """`encoder.safetensors`: the adapted frame encoder in fp16, about 1.4 MB, stored and read back as is."""
    weights = b"\x3c" * 1_500_000
    header = json.dumps(
        {"encoder.w": {"dtype": "F16", "shape": [750_000], "data_offsets": [0, len(weights)]}}
    )
    encoder = struct.pack("<Q", len(header)) + header.encode() + weights
    adapter = registry.create(METADATA, {**peft_files(), "encoder.safetensors": encoder})
    sizes = {f.name: f.size_bytes for f in adapter.files}
    assert sizes["encoder.safetensors"] == len(encoder)
    assert registry.file_path(adapter.id, "encoder.safetensors").read_bytes() == encoder
    assert registry.get(adapter.id).files == adapter.files


def test_activation_is_persisted_across_restarts(tmp_path, make_engine):
    engine = make_engine("db.sqlite3")
    registry = AdapterRegistry(engine, tmp_path / "adapters")
    adapter = registry.create(METADATA, peft_files())
    assert registry.active().adapter is None
    assert registry.activate(adapter.id).adapter.id == adapter.id
    engine.dispose()
    restarted = AdapterRegistry(make_engine("db.sqlite3"), tmp_path / "adapters")
    active = restarted.active()
    assert active.adapter.id == adapter.id and active.adapter.active and active.activated_at is not None
    with pytest.raises(ConflictError, match="active"):
        restarted.delete(adapter.id)
    assert restarted.deactivate().adapter is None
    restarted.delete(adapter.id)
    assert not (tmp_path / "adapters" / adapter.id).exists()
    with pytest.raises(NotFoundError):
        restarted.activate(adapter.id)


def test_orphan_directories_are_removed_at_start(tmp_path, make_engine, database_url):
    """On SQLite one process owns the directory: every uncommitted directory is an orphan. On
    PostgreSQL replicas share it, and a fresh one may be another replica's upload in flight."""
    root = tmp_path / "adapters"
    dead, in_flight = root / ".staging-dead", root / ".staging-in-flight"
    dead.mkdir(parents=True)
    in_flight.mkdir()
    old = time.time() - ORPHAN_AGE_S - 1
    os.utime(dead, (old, old))
    AdapterRegistry(make_engine("db.sqlite3"), root)
    assert list(root.iterdir()) == ([] if database_url is None else [in_flight])
