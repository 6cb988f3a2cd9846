"""Which LoRA adapter serves: activation, deactivation, restore after restart, and the registry poller.

The adapter registry in the memory service is the source of truth for the active adapter (it persists
the choice). This service keeps a copy of every adapter it loaded under its data directory and the last
active id in `state.json`, so that after a restart with the memory service down it still serves the
adapter it served before. The poller (every `adapter_poll_s`) follows the registry: it activates newly
published adapters whose forgetting gate passed and whose job asked for activation, and it follows an
activation or deactivation made elsewhere.
"""

from __future__ import annotations

import asyncio
import logging
import os
import shutil
from datetime import datetime
from pathlib import Path
from typing import Any

from starlette.concurrency import run_in_threadpool

from expres.schemas.inference import ActivationResponse, AdapterInfo, AdapterList
from expres.schemas.jobs import Adapter
from expres.services.common.exceptions import ConflictError, ServiceError
from expres.services.common.state_file import read_state, write_state
from expres.services.inference.engine import PolicyEngine
from expres.services.inference.memory_link import MemoryLink
from expres.services.inference.trigger import AdaptationTrigger

logger = logging.getLogger("expres.inference.adapters")
STATE_FILE = "state.json"


def gate_passed(adapter: Adapter) -> bool | None:
    gate = adapter.metrics.get("gate")
    return bool(gate["passed"]) if isinstance(gate, dict) and "passed" in gate else None


def wants_activation(adapter: Adapter) -> bool:
    """Published by a job that asked for activation and passed its gate."""
    return bool(adapter.metrics.get("activate", True)) and gate_passed(adapter) is True


class AdapterManager:
    def __init__(
        self,
        engine: PolicyEngine,
        memory: MemoryLink,
        directory: Path,
        trigger: AdaptationTrigger,
        max_loaded: int = 4,
    ) -> None:
        if max_loaded < 2:
            raise ValueError(
                f"max_loaded must be >= 2 (the serving adapter and the one before it), got {max_loaded}"
            )
        self.engine = engine
        self.max_loaded = max_loaded
        self._served: list[str] = []  # adapter ids in the order they last served, most recent last
        self.memory = memory
        self.directory = directory
        self.trigger = trigger
        self._lock = asyncio.Lock()
        self._watermark: datetime | None = None  # adapters created up to here were considered
        self._local_active: str | None = None
        self._first_start = not (directory / STATE_FILE).is_file()
        directory.mkdir(parents=True, exist_ok=True)
        self._written_state: dict[str, Any] | None = None
        self._read_state()

    @property
    def active_id(self) -> str | None:
        return self.engine.active_adapter_id

    # --- requests --------------------------------------------------------------------------------------
    async def listing(self) -> AdapterList:
        adapters = await self.memory.call("list adapters", self.memory.client.list_adapters())
        return AdapterList(items=[self._info(a) for a in adapters], active_adapter_id=self.active_id)

    async def activate(self, adapter_id: str) -> ActivationResponse:
        async with self._lock:
            adapter = await self.memory.call(
                f"find adapter {adapter_id}", self.memory.client.get_adapter(adapter_id)
            )
            return await self._activate(adapter)

    async def deactivate(self) -> ActivationResponse:
        async with self._lock:
            await self.memory.call("deactivate the adapter", self.memory.client.deactivate_adapter())
            return await self._serve(None)

    # --- start-up and polling --------------------------------------------------------------------------
    async def restore(self) -> None:
        """Serve what the registry says is active; if the registry is unreachable, what served last."""
        try:
            await self.poll()
        except ServiceError as exc:
            logger.warning("adapter registry unreachable at start-up, restoring the local copy: %s", exc)
            async with self._lock:
                await self._restore_local()

    async def poll(self) -> str | None:
        """Follow the registry once: activate the newest adapter published since the last poll that
        passed its gate, else follow the registry's active adapter. Returns what it activated."""
        async with self._lock:
            adapters = await self.memory.call("list adapters", self.memory.client.list_adapters())
            if self._first_start:
                # First start on this data directory: what exists was published before this service.
                self._watermark = max((a.created_at for a in adapters), default=None)
                self._first_start = False
            fresh = sorted(
                (a for a in adapters if self._watermark is None or a.created_at > self._watermark),
                key=lambda a: a.created_at,
            )
            candidates = [a for a in fresh if wants_activation(a) and self._compatible(a)]
            if fresh:
                self._watermark = fresh[-1].created_at
            if candidates:
                await self._activate(candidates[-1])
                return candidates[-1].id
            registry_active = next((a for a in adapters if a.active), None)
            if registry_active is None:
                if self.active_id is not None:
                    await self._serve(None)
            elif registry_active.id != self.active_id:
                await self._activate(registry_active, persist=False)
            await self._write_state()
            return None

    # --- internals -------------------------------------------------------------------------------------
    async def _activate(self, adapter: Adapter, persist: bool = True) -> ActivationResponse:
        if not self._compatible(adapter):
            raise ConflictError(
                f"adapter {adapter.id} was trained for checkpoint {adapter.base_checkpoint_id} / encoder "
                f"{adapter.encoder_id}; this service serves {self.engine.policy.checkpoint_id} / "
                f"{self.engine.policy.encoder_id}"
            )
        if not self.engine.is_loaded(adapter.id):
            directory = self.directory / adapter.id
            if not (directory / "adapter_model.safetensors").is_file():
                await self._download(adapter.id, directory)
            try:
                await self.engine.load_adapter(adapter.id, directory)
            except ValueError as exc:
                raise ConflictError(f"adapter {adapter.id} cannot be loaded into this policy: {exc}") from exc
        if persist:
            await self.memory.call(
                f"activate adapter {adapter.id}", self.memory.client.activate_adapter(adapter.id)
            )
        return await self._serve(adapter.id)

    async def _serve(self, adapter_id: str | None) -> ActivationResponse:
        previous = self.active_id
        swap_s = await self.engine.swap(adapter_id)
        self._local_active = adapter_id
        await self._write_state()
        if adapter_id is not None:
            self._served = [a for a in self._served if a != adapter_id] + [adapter_id]
        await self._unload_beyond_limit(keep={adapter_id, previous})
        if previous != adapter_id:
            await run_in_threadpool(self.trigger.adapter_changed)
            logger.info("serving adapter changed", extra={"previous": previous, "active": adapter_id})
        return ActivationResponse(
            active_adapter_id=adapter_id, previous_adapter_id=previous, swap_ms=swap_s * 1000
        )

    async def _unload_beyond_limit(self, keep: set[str | None]) -> None:
        """A long deployment adapts again and again: keep `max_loaded` adapters in the policy (the least
        recently served go first, never the serving one or the one before it); their files stay on disk."""
        loaded = self.engine.loaded_adapter_ids
        by_age = sorted(loaded, key=lambda a: self._served.index(a) if a in self._served else -1)
        for adapter_id in by_age:
            if len(loaded) <= self.max_loaded:
                break
            if adapter_id in keep:
                continue
            await self.engine.unload_adapter(adapter_id)
            loaded.remove(adapter_id)
            logger.info("adapter unloaded", extra={"adapter_id": adapter_id})
        self._served = [a for a in self._served if a in loaded]  # bounded by max_loaded, not by history

    async def _download(self, adapter_id: str, directory: Path) -> None:
        staging = self.directory / f".download-{adapter_id}"
        shutil.rmtree(staging, ignore_errors=True)
        try:
            await self.memory.call(
                f"download adapter {adapter_id}", self.memory.client.download_adapter(adapter_id, staging)
            )
            shutil.rmtree(directory, ignore_errors=True)
            os.replace(staging, directory)
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    async def _restore_local(self) -> None:
        adapter_id = self._local_active
        directory = self.directory / adapter_id if adapter_id else None
        if adapter_id is None or directory is None or not directory.is_dir():
            await self._serve(None)
            return
        try:
            await self.engine.load_adapter(adapter_id, directory)
        except ValueError as exc:
            logger.error("cannot restore adapter %s from %s: %s", adapter_id, directory, exc)
            await self._serve(None)
            return
        await self._serve(adapter_id)

    def _compatible(self, adapter: Adapter) -> bool:
        policy = self.engine.policy
        return adapter.base_checkpoint_id == policy.checkpoint_id and adapter.encoder_id == policy.encoder_id

    def _info(self, adapter: Adapter) -> AdapterInfo:
        return AdapterInfo(
            id=adapter.id,
            created_at=adapter.created_at,
            job_id=adapter.job_id,
            method=adapter.method,
            base_checkpoint_id=adapter.base_checkpoint_id,
            encoder_id=adapter.encoder_id,
            metrics=adapter.metrics,
            gate_passed=gate_passed(adapter),
            compatible=self._compatible(adapter),
            active=adapter.id == self.active_id,
            loaded=self.engine.is_loaded(adapter.id),
        )

    def _read_state(self) -> None:
        state = read_state(self.directory / STATE_FILE)
        if state is None:
            return
        self._written_state = state
        self._local_active = state.get("active")
        watermark = state.get("watermark")
        self._watermark = datetime.fromisoformat(watermark) if watermark else None

    async def _write_state(self) -> None:
        state = {
            "active": self._local_active,
            "watermark": self._watermark.isoformat() if self._watermark else None,
        }
        if state != self._written_state:  # the poller calls this every few seconds: no fsync for nothing
            # fsynced, so off the event loop like every other blocking write
            await run_in_threadpool(write_state, self.directory / STATE_FILE, state)
            self._written_state = state
