"""The serving policy behind the dynamic batcher: batched forward passes, embeddings, adapter loads.

Every use of the policy goes through the batcher's worker threads, so torch never runs on the event
loop. Each request names the adapter it wants (None: the base); a batch embeds all its frames in one
encoder pass and runs the trunk once per adapter among its rows (the policy keeps one trace per adapter,
so rows of different sites share a batch). That pass is the base encoder's, whose embedding the memory
stores and retrieval, routing and steering compare; the rows of an adapter that brings its own encoder
are embedded a second time, by that encoder, for its trunk. Loading and unloading adapters are control
calls that run alone, between batches.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from expres.services.inference.batcher import BatchInfo, DynamicBatcher, Ticket
from expres.services.policy.protocol import Policy
from expres.services.policy.steering import SteeringPrior

EMBED_CHUNK = 32  # frames per encoder pass when embedding a demonstration
WARM_UP_INSTRUCTION = "warm up"
WARM_UP_IMAGE_SIZE = 32  # a swap only retraces the trunk; any frame size does


@dataclass(frozen=True)
class ActItem:
    pixels: np.ndarray  # uint8 (S, S, 3)
    instruction: str
    state: np.ndarray | None  # float32 (state_dim,)
    adapter_id: str | None = None  # the loaded adapter that computes this row; None: the base
    embedding: np.ndarray | None = None  # float32 (D,): already embedded (a routed first query)
    prior: SteeringPrior | None = None  # stored successes that steer this row's chunk
    keep_frame: bool = False  # answer the frame as the encoder took it (the memory keeps it)


@dataclass(frozen=True)
class ActResult:
    chunk: np.ndarray  # float32 (H, 7)
    embedding: np.ndarray  # float32 (D,)
    adapter_id: str | None
    frame: np.ndarray | None = None  # uint8 (S, S, 3): the encoder's input, when the item asked for it


class PolicyEngine:
    def __init__(self, policy: Policy, max_batch: int, max_wait_s: float, workers: int = 1) -> None:
        self.policy = policy
        self.batcher: DynamicBatcher[ActItem, ActResult] = DynamicBatcher(
            self._run_batch, max_batch, max_wait_s, name="policy-batcher", workers=workers
        )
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
        return (await self._in_chunks(self.policy.embed, frames)).astype(np.float32, copy=False)

    async def encoder_frames(self, frames: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) -> uint8 (N, S, S, 3) as the encoder takes them, in chunks like `embed`."""
        return await self._in_chunks(self.policy.encoder_frames, frames)

    async def _in_chunks(self, call: Callable[[np.ndarray], np.ndarray], frames: np.ndarray) -> np.ndarray:
        parts = []
        for start in range(0, len(frames), EMBED_CHUNK):
            parts.append(await self.batcher.call(partial(call, frames[start : start + EMBED_CHUNK])))
        return np.concatenate(parts)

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

    async def prepare(self, adapter_id: str | None) -> float:
        """Traces `adapter_id`'s trunk (None: the base) before it serves, so that no request pays for
        it; returns the seconds it took."""
        return await self.batcher.call(lambda: self._prepare(adapter_id))

    async def warm_up(self, image_size: int) -> None:
        """Forward passes on a blank frame, with and without a proprio state, before serving: the first
        requests then pay neither the traces (~0.3 s) nor torch's first allocations."""
        await self.batcher.call(lambda: self._warm(image_size))

    # --- on the batcher thread -------------------------------------------------------------------------
    def _run_batch(self, items: Sequence[ActItem]) -> list[ActResult]:
        embeddings = np.zeros((len(items), self.policy.embed_dim), np.float32)
        to_embed = [i for i, item in enumerate(items) if item.embedding is None]
        if to_embed:
            embeddings[to_embed] = self.policy.embed(np.stack([items[i].pixels for i in to_embed]))
        for i, item in enumerate(items):
            if item.embedding is not None:
                embeddings[i] = item.embedding
        chunks: list[np.ndarray | None] = [None] * len(items)
        # One trunk pass per adapter among the rows, and the trunk takes a state for all rows or for
        # none: rows with and without one run apart.
        groups: dict[tuple[str | None, bool], list[int]] = {}
        for i, item in enumerate(items):
            groups.setdefault((item.adapter_id, item.state is not None), []).append(i)
        for (adapter_id, with_state), rows in groups.items():
            states = np.stack([items[i].state for i in rows]) if with_state else None  # type: ignore[misc]
            name = None if adapter_id is None else self._names[adapter_id]
            priors = [items[i].prior for i in rows]
            own_encoder = name is not None and self.policy.adapts_encoder(name)
            out = self.policy.act_with_adapter(
                name,
                (
                    self.policy.embed_for(name, np.stack([items[i].pixels for i in rows]))
                    if own_encoder
                    else embeddings[rows]
                ),
                [items[i].instruction for i in rows],
                states,
                priors if any(prior is not None for prior in priors) else None,
            )
            for row, chunk in zip(rows, out, strict=True):
                chunks[row] = chunk
        frames: list[np.ndarray | None] = [None] * len(items)
        to_keep = [i for i, item in enumerate(items) if item.keep_frame]
        if to_keep:
            for i, frame in zip(
                to_keep, self.policy.encoder_frames(np.stack([items[i].pixels for i in to_keep])), strict=True
            ):
                frames[i] = frame.copy()  # a view would keep the whole batch's array alive in the cache
        results = []
        for i, chunk in enumerate(chunks):
            assert chunk is not None  # every row is in exactly one group
            results.append(
                ActResult(np.asarray(chunk, dtype=np.float32), embeddings[i], items[i].adapter_id, frames[i])
            )
        return results

    # Loading or deleting an adapter drops every trace of the trunk; each ends by tracing the base and
    # the adapters that were loaded again (`_warm`), so the next requests do not pay for it.
    def _load(self, adapter_id: str, directory: Path) -> None:
        if adapter_id in self._names:
            return
        name = _policy_name(adapter_id)
        self.policy.load_adapter(name, directory)
        self._names[adapter_id] = name
        self._warm_all()

    def _unload(self, adapter_id: str) -> None:
        name = self._names.pop(adapter_id, None)
        if name is None:
            return
        self.policy.delete_adapter(name)
        self._warm_all()

    def _prepare(self, adapter_id: str | None) -> float:
        if adapter_id is not None and adapter_id not in self._names:
            raise KeyError(f"adapter {adapter_id!r} is not loaded")
        started = time.perf_counter()
        self._warm(WARM_UP_IMAGE_SIZE, adapter_id)
        return time.perf_counter() - started

    def _warm_all(self) -> None:
        for adapter_id in [None, *self._names]:
            self._warm(WARM_UP_IMAGE_SIZE, adapter_id)

    def _warm(self, image_size: int, adapter_id: str | None = None) -> None:
        frame = np.zeros((image_size, image_size, 3), np.uint8)
        items = [ActItem(frame, WARM_UP_INSTRUCTION, None, adapter_id)]
        if self.state_dim:
            items.append(
                ActItem(frame, WARM_UP_INSTRUCTION, np.zeros(self.state_dim, np.float32), adapter_id)
            )
        self._run_batch(items)


def _policy_name(adapter_id: str) -> str:
    # PEFT adapter names become module attribute names: keep them to identifier characters.
    return "adapter_" + re.sub(r"[^A-Za-z0-9_]", "_", adapter_id)
