"""The serving policy behind the dynamic batcher: batched forward passes, embeddings, adapter swaps.

Every use of the policy goes through the batcher's worker threads, so torch never runs on the event
loop. Batches may overlap one another (several workers), but an adapter swap is a control call that runs
alone, between batches: each batch, and so each request, runs wholly on one adapter, and the adapter id
it reports is the one it used.
"""

from __future__ import annotations

import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from expres.services.inference.batcher import BatchInfo, DynamicBatcher, Ticket
from expres.services.policy.protocol import Policy

EMBED_CHUNK = 32  # frames per encoder pass when embedding a demonstration
WARM_UP_INSTRUCTION = "warm up"
WARM_UP_IMAGE_SIZE = 32  # a swap only retraces the trunk; any frame size does


@dataclass(frozen=True)
class ActItem:
    pixels: np.ndarray  # uint8 (S, S, 3)
    instruction: str
    state: np.ndarray | None  # float32 (state_dim,)


@dataclass(frozen=True)
class ActResult:
    chunk: np.ndarray  # float32 (H, 7)
    embedding: np.ndarray  # float32 (D,)
    adapter_id: str | None


class PolicyEngine:
    def __init__(self, policy: Policy, max_batch: int, max_wait_s: float, workers: int = 1) -> None:
        self.policy = policy
        self.batcher: DynamicBatcher[ActItem, ActResult] = DynamicBatcher(
            self._run_batch, max_batch, max_wait_s, name="policy-batcher", workers=workers
        )
        self.active_adapter_id: str | None = None  # written only by control calls, which run alone
        self._names: dict[str, str] = {}  # adapter id -> name inside the policy

    @property
    def state_dim(self) -> int:
        return self.policy.state_dim

    @property
    def execute_steps(self) -> int:
        return self.policy.execute_steps

    def start(self) -> None:
        self.batcher.start()

    def stop(self) -> None:
        self.batcher.stop()

    # --- on the event loop -----------------------------------------------------------------------------
    def expect(self) -> Ticket:
        return self.batcher.expect()

    async def act(self, item: ActItem, ticket: Ticket | None = None) -> tuple[ActResult, BatchInfo]:
        return await self.batcher.infer(item, ticket)

    async def embed(self, frames: np.ndarray) -> np.ndarray:
        """uint8 (N, S, S, 3) -> float32 (N, D), in encoder passes of at most EMBED_CHUNK frames that
        interleave with serving batches (a long demonstration does not stall `/v1/act`)."""
        parts = []
        for start in range(0, len(frames), EMBED_CHUNK):
            parts.append(
                await self.batcher.call(partial(self.policy.embed, frames[start : start + EMBED_CHUNK]))
            )
        return np.concatenate(parts).astype(np.float32, copy=False)

    async def tokenize(self, instruction: str) -> list[int]:
        return await self.batcher.call(lambda: self.policy.tokenize(instruction))

    def is_loaded(self, adapter_id: str) -> bool:
        return adapter_id in self._names

    @property
    def loaded_adapter_ids(self) -> list[str]:
        return list(self._names)

    async def load_adapter(self, adapter_id: str, directory: Path) -> None:
        await self.batcher.call(lambda: self._load(adapter_id, directory))

    async def unload_adapter(self, adapter_id: str) -> None:
        await self.batcher.call(lambda: self._unload(adapter_id))

    async def swap(self, adapter_id: str | None) -> float:
        """Make `adapter_id` (None: the base) serve from the next batch on; returns the swap's seconds
        (the trunk's new traces included, so that no request pays for them)."""
        return await self.batcher.call(lambda: self._swap(adapter_id))

    async def warm_up(self, image_size: int) -> None:
        """Forward passes on a blank frame, with and without a proprio state, before serving: the first
        requests then pay neither the traces (~0.3 s) nor torch's first allocations."""
        await self.batcher.call(lambda: self._warm(image_size))

    # --- on the batcher thread -------------------------------------------------------------------------
    def _run_batch(self, items: Sequence[ActItem]) -> list[ActResult]:
        embeddings = self.policy.embed(np.stack([item.pixels for item in items]))
        chunks: list[np.ndarray | None] = [None] * len(items)
        # The trunk takes a state for all rows or for none: rows with and without one run apart.
        with_state = [i for i, item in enumerate(items) if item.state is not None]
        without_state = [i for i, item in enumerate(items) if item.state is None]
        for rows in (with_state, without_state):
            if rows:
                states = np.stack([items[i].state for i in rows]) if rows is with_state else None  # type: ignore[misc]
                out = self.policy.act_from_embedding(
                    embeddings[rows], [items[i].instruction for i in rows], states
                )
                for row, chunk in zip(rows, out, strict=True):
                    chunks[row] = chunk
        adapter_id = self.active_adapter_id
        results = []
        for i, chunk in enumerate(chunks):
            assert chunk is not None  # every row is in exactly one of the two groups
            results.append(ActResult(np.asarray(chunk, dtype=np.float32), embeddings[i], adapter_id))
        return results

    # Every change of the trunk's adapters drops its traces; each ends by tracing again (`_warm`), so the
    # next request does not pay for it.
    def _load(self, adapter_id: str, directory: Path) -> None:
        if adapter_id in self._names:
            return
        name = _policy_name(adapter_id)
        self.policy.load_adapter(name, directory)
        self._names[adapter_id] = name
        self._warm(WARM_UP_IMAGE_SIZE)

    def _unload(self, adapter_id: str) -> None:
        name = self._names.pop(adapter_id, None)
        if name is None:
            return
        if self.active_adapter_id == adapter_id:
            self._set_active(None)
        self.policy.delete_adapter(name)
        self._warm(WARM_UP_IMAGE_SIZE)

    def _swap(self, adapter_id: str | None) -> float:
        started = time.perf_counter()
        self._set_active(adapter_id)
        self._warm(WARM_UP_IMAGE_SIZE)
        return time.perf_counter() - started

    def _set_active(self, adapter_id: str | None) -> None:
        if adapter_id is not None and adapter_id not in self._names:
            raise KeyError(f"adapter {adapter_id!r} is not loaded")
        self.policy.set_adapter(None if adapter_id is None else self._names[adapter_id])
        self.active_adapter_id = adapter_id

    def _warm(self, image_size: int) -> None:
        frame = np.zeros((image_size, image_size, 3), np.uint8)
        items = [ActItem(frame, WARM_UP_INSTRUCTION, None)]
        if self.state_dim:
            items.append(ActItem(frame, WARM_UP_INSTRUCTION, np.zeros(self.state_dim, np.float32)))
        self._run_batch(items)


def _policy_name(adapter_id: str) -> str:
    # PEFT adapter names become module attribute names: keep them to identifier characters.
    return "adapter_" + re.sub(r"[^A-Za-z0-9_]", "_", adapter_id)
