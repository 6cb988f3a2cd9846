"""Which LoRA adapter serves at each site: activation, deactivation, canaries, restore after restart,
the registry poller, and the adapters kept loaded.

The adapter registry in the memory service is the source of truth for what serves where (it persists
each site's active adapter and its canary). This service keeps a copy of every adapter it loaded under
its data directory and the last per-site map in `state.json`, so that after a restart with the memory
service down it still serves what it served before. The poller (every `adapter_poll_s`) follows the
registry: a newly published adapter whose gate passed and whose job asked for activation starts a canary
at its site (or, with canaries off, becomes its site's adapter at once), and activations, deactivations
and canary decisions made elsewhere are followed.

At most `max_loaded` adapters stay loaded in the policy; the least recently used go first (never one a
request is using), and an adapter needed again is loaded from its local copy on demand.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import os
import shutil
import time
from collections import Counter
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import datetime
from pathlib import Path
from typing import Any

from starlette.concurrency import run_in_threadpool

from expres.schemas.defaults import DEFAULT_SITE
from expres.schemas.inference import ActivationResponse, AdapterInfo, AdapterList, CanaryArm, SiteServing
from expres.schemas.jobs import Adapter, Canary, CanaryRule, SiteMap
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


def canary_arm(episode_id: str, candidate_id: str, share: float) -> CanaryArm:
    """The arm of an episode: a hash of (episode, candidate), so a retried request stays on its arm and
    each new candidate draws its own split."""
    digest = hashlib.sha256(f"{candidate_id}/{episode_id}".encode()).digest()
    return "candidate" if int.from_bytes(digest[:8], "big") / 2**64 < share else "incumbent"


class AdapterManager:
    def __init__(
        self,
        engine: PolicyEngine,
        memory: MemoryLink,
        directory: Path,
        trigger: AdaptationTrigger,
        max_loaded: int = 4,
        canary_rule: CanaryRule | None = None,
    ) -> None:
        if max_loaded < 2:
            raise ValueError(f"max_loaded must be >= 2 (a site's adapter and its canary), got {max_loaded}")
        self.engine = engine
        self.max_loaded = max_loaded
        self.canary_rule = canary_rule  # None: a gate-passed adapter is activated at once
        self.memory = memory
        self.directory = directory
        self.trigger = trigger
        self._lock = asyncio.Lock()  # registry changes and loads, one at a time
        self._watermark: datetime | None = None  # adapters created up to here were considered
        self._sites: dict[str, str] = {}  # site -> its active adapter
        self._canaries: dict[str, Canary] = {}  # site -> its running canary
        self._last_used: dict[str, float] = {}  # loaded adapter -> when a request last used it
        self._in_use: Counter[str] = Counter()
        self._first_start = not (directory / STATE_FILE).is_file()
        directory.mkdir(parents=True, exist_ok=True)
        self._written_state: dict[str, Any] | None = None
        self._read_state()

    # --- serving ---------------------------------------------------------------------------------------
    @property
    def active_id(self) -> str | None:
        """The default site's adapter (a one-site deployment's)."""
        return self._sites.get(DEFAULT_SITE)

    def site_adapters(self) -> dict[str, str]:
        return dict(self._sites)

    @property
    def any_serving(self) -> bool:
        """Some site has an adapter or a canary: only then can a route choose anything but the base."""
        return bool(self._sites or self._canaries)

    def canaries(self) -> dict[str, Canary]:
        """Each site's running canary, as last read from the registry."""
        return dict(self._canaries)

    def serving(self, site: str, episode_id: str | None) -> tuple[str | None, CanaryArm | None]:
        """The adapter that serves an episode at `site` (None: the base) and its canary arm, if any. A
        query without an episode cannot report an outcome, so it gets the incumbent."""
        canary = self._canaries.get(site)
        if canary is None:
            return self._sites.get(site), None
        if episode_id is None:
            return canary.incumbent.adapter_id, None
        arm = canary_arm(episode_id, str(canary.candidate.adapter_id), canary.rule.share)
        chosen = canary.candidate if arm == "candidate" else canary.incumbent
        return chosen.adapter_id, arm

    @asynccontextmanager
    async def using(self, adapter_id: str | None) -> AsyncIterator[str | None]:
        """Holds `adapter_id` loaded while a request uses it (loading it on demand); yields the adapter
        that will serve: `adapter_id`, or None (the base) when it cannot be loaded."""
        if adapter_id is None:
            yield None
            return
        served: str | None = adapter_id
        self._in_use[adapter_id] += 1
        try:
            if not self.engine.is_loaded(adapter_id):
                try:
                    async with self._lock:
                        await self._load(adapter_id)
                except (ServiceError, ValueError) as exc:
                    logger.warning("adapter %s cannot be loaded, the base serves: %s", adapter_id, exc)
                    served = None
            if served is not None:
                self._last_used[adapter_id] = time.monotonic()
            yield served
        finally:
            self._in_use[adapter_id] -= 1
            if not self._in_use[adapter_id]:
                del self._in_use[adapter_id]

    # --- requests --------------------------------------------------------------------------------------
    async def listing(self, site: str | None = None) -> AdapterList:
        """The registry and what serves where; `site`: only that site's (a site-bound caller's view)."""
        adapters = await self.memory.call("list adapters", self.memory.client.list_adapters())
        sites = sorted(set(self._sites) | set(self._canaries))
        if site is not None:
            adapters = [a for a in adapters if a.site == site]
            sites = [site] if site in sites else []
        return AdapterList(
            items=[self._info(a) for a in adapters],
            active_adapter_id=self.active_id if site in (None, DEFAULT_SITE) else None,
            sites=[
                SiteServing(
                    site=site, active_adapter_id=self._sites.get(site), canary=self._canaries.get(site)
                )
                for site in sites
            ],
        )

    async def activate(self, adapter_id: str) -> ActivationResponse:
        async with self._lock:
            adapter = await self.memory.call(
                f"find adapter {adapter_id}", self.memory.client.get_adapter(adapter_id)
            )
            self._check_compatible(adapter)
            started = time.perf_counter()
            await self._load(adapter.id)
            await self.memory.call(
                f"activate adapter {adapter.id}", self.memory.client.activate_adapter(adapter.id)
            )
            previous = self._sites.get(adapter.site)
            await self._follow(await self._site_map())
            return ActivationResponse(
                site=adapter.site,
                active_adapter_id=self._sites.get(adapter.site),
                previous_adapter_id=previous,
                swap_ms=(time.perf_counter() - started) * 1000,
            )

    async def deactivate(self, site: str | None = None) -> ActivationResponse:
        async with self._lock:
            previous = self._sites.get(site or DEFAULT_SITE)
            await self.memory.call("deactivate", self.memory.client.deactivate_adapter(site))
            await self._follow(await self._site_map())
            return ActivationResponse(
                site=site or DEFAULT_SITE, active_adapter_id=None, previous_adapter_id=previous, swap_ms=0.0
            )

    async def start_canary(self, adapter_id: str, rule: CanaryRule | None) -> SiteServing:
        async with self._lock:
            adapter = await self.memory.call(
                f"find adapter {adapter_id}", self.memory.client.get_adapter(adapter_id)
            )
            self._check_compatible(adapter)
            await self._load(adapter.id)
            await self.memory.call(
                f"start a canary of {adapter.id}",
                self.memory.client.start_canary(adapter.id, rule or self.canary_rule or CanaryRule()),
            )
            await self._follow(await self._site_map())
            return SiteServing(
                site=adapter.site,
                active_adapter_id=self._sites.get(adapter.site),
                canary=self._canaries.get(adapter.site),
            )

    async def decide_canary(self, site: str, decision: str) -> SiteServing:
        """An operator ends a site's canary by hand: `promoted` or `rolled_back`."""
        async with self._lock:
            client = self.memory.client
            pending = client.promote_canary(site) if decision == "promoted" else client.rollback_canary(site)
            await self.memory.call(f"decide the canary of site {site}", pending)
            await self._follow(await self._site_map())
            return SiteServing(site=site, active_adapter_id=self._sites.get(site), canary=None)

    async def follow_registry(self) -> None:
        async with self._lock:
            await self._follow(await self._site_map())

    # --- start-up and polling --------------------------------------------------------------------------
    async def restore(self) -> None:
        """Serve what the registry says; if the registry is unreachable, what served last."""
        try:
            await self.poll()
        except ServiceError as exc:
            logger.warning("adapter registry unreachable at start-up, restoring the local copies: %s", exc)
            async with self._lock:
                await self._restore_local()

    async def poll(self) -> str | None:
        """Follow the registry once: an adapter published since the last poll that passed its gate starts
        a canary at its site (or is activated, with canaries off); then follow the site map. Returns the
        adapter it put forward, if any."""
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
            if fresh:
                self._watermark = fresh[-1].created_at
            newest: dict[str, Adapter] = {}
            for adapter in fresh:
                if wants_activation(adapter) and self._compatible(adapter):
                    newest[adapter.site] = adapter  # a site's newest candidate supersedes older ones
            for adapter in newest.values():
                await self._put_forward(adapter)
            await self._follow(await self._site_map())
            return next(iter(newest.values())).id if len(newest) == 1 else None

    # --- internals -------------------------------------------------------------------------------------
    async def _put_forward(self, adapter: Adapter) -> None:
        try:
            await self._load(adapter.id)
            if self.canary_rule is None:
                await self.memory.call(
                    f"activate adapter {adapter.id}", self.memory.client.activate_adapter(adapter.id)
                )
            else:
                await self.memory.call(
                    f"start a canary of {adapter.id}",
                    self.memory.client.start_canary(adapter.id, self.canary_rule),
                )
            logger.info(
                "new adapter put forward",
                extra={
                    "adapter_id": adapter.id,
                    "site": adapter.site,
                    "canary": self.canary_rule is not None,
                },
            )
        except (ConflictError, ValueError) as exc:
            logger.warning("new adapter %s not put forward: %s", adapter.id, exc)

    async def _site_map(self) -> SiteMap:
        return await self.memory.call("read the site map", self.memory.client.site_map())

    async def _follow(self, site_map: SiteMap) -> None:
        """Serve what the registry's site map says (incompatible adapters: the base, with a warning)."""
        sites: dict[str, str] = {}
        canaries: dict[str, Canary] = {}
        for entry in site_map.sites:
            if entry.adapter is not None:
                if self._compatible(entry.adapter):
                    sites[entry.site] = entry.adapter.id
                else:
                    logger.warning("site %s: adapter %s is not for this policy", entry.site, entry.adapter.id)
            if entry.canary is not None and entry.canary.candidate.adapter_id is not None:
                canaries[entry.site] = entry.canary
        changed = sites != self._sites
        previous = dict(self._sites)
        self._sites, self._canaries = sites, canaries
        for adapter_id in [*sites.values(), *(c.candidate.adapter_id for c in canaries.values())]:
            if adapter_id is not None and not self.engine.is_loaded(adapter_id):
                try:
                    await self._load(adapter_id)
                except (ServiceError, ValueError) as exc:  # loaded on demand later, else the base serves
                    logger.warning("adapter %s not loaded now: %s", adapter_id, exc)
        await self._write_state()
        if changed:
            await run_in_threadpool(self.trigger.adapter_changed)
            logger.info("serving adapters changed", extra={"previous": previous, "sites": sites})

    async def _load(self, adapter_id: str) -> None:
        """Loads the adapter (from the local copy, else downloaded) and traces it; then unloads the
        least recently used beyond `max_loaded`. The caller holds `_lock`."""
        if self.engine.is_loaded(adapter_id):
            return
        directory = self.directory / adapter_id
        if not (directory / "adapter_model.safetensors").is_file():
            await self._download(adapter_id, directory)
        try:
            await self.engine.load_adapter(adapter_id, directory)
        except ValueError as exc:
            raise ConflictError(f"adapter {adapter_id} cannot be loaded into this policy: {exc}") from exc
        self._last_used[adapter_id] = time.monotonic()
        await self._unload_beyond_limit(keep=adapter_id)

    async def _unload_beyond_limit(self, keep: str) -> None:
        loaded = self.engine.loaded_adapter_ids
        serving = set(self._sites.values()) | {
            c.candidate.adapter_id for c in self._canaries.values() if c.candidate.adapter_id
        }
        # Least recently used first; among those, adapters no site serves before those that serve one.
        by_age = sorted(loaded, key=lambda a: (a in serving, self._last_used.get(a, 0.0)))
        for adapter_id in by_age:
            if len(loaded) <= self.max_loaded:
                break
            if adapter_id == keep or adapter_id in self._in_use:
                continue
            await self.engine.unload_adapter(adapter_id)
            loaded.remove(adapter_id)
            self._last_used.pop(adapter_id, None)
            logger.info("adapter unloaded", extra={"adapter_id": adapter_id})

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
        restored: dict[str, str] = {}
        for site, adapter_id in self._sites.items():
            directory = self.directory / adapter_id
            if not directory.is_dir():
                continue
            try:
                await self.engine.load_adapter(adapter_id, directory)
            except ValueError as exc:
                logger.error("cannot restore adapter %s from %s: %s", adapter_id, directory, exc)
                continue
            restored[site] = adapter_id
        self._sites, self._canaries = restored, {}
        await self._write_state()

    def _compatible(self, adapter: Adapter) -> bool:
        policy = self.engine.policy
        return adapter.base_checkpoint_id == policy.checkpoint_id and adapter.encoder_id == policy.encoder_id

    def _check_compatible(self, adapter: Adapter) -> None:
        if not self._compatible(adapter):
            raise ConflictError(
                f"adapter {adapter.id} was trained for checkpoint {adapter.base_checkpoint_id} / encoder "
                f"{adapter.encoder_id}; this service serves {self.engine.policy.checkpoint_id} / "
                f"{self.engine.policy.encoder_id}"
            )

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
            site=adapter.site,
            active=self._sites.get(adapter.site) == adapter.id,
            canary=(self._canaries.get(adapter.site) is not None)
            and self._canaries[adapter.site].candidate.adapter_id == adapter.id,
            loaded=self.engine.is_loaded(adapter.id),
        )

    def _read_state(self) -> None:
        state = read_state(self.directory / STATE_FILE)
        if state is None:
            return
        self._written_state = state
        sites = state.get("sites")
        if sites is None and state.get("active"):  # a state file from before sites: the default site's
            sites = {DEFAULT_SITE: state["active"]}
        self._sites = dict(sites or {})
        watermark = state.get("watermark")
        self._watermark = datetime.fromisoformat(watermark) if watermark else None

    async def _write_state(self) -> None:
        state = {
            "sites": dict(sorted(self._sites.items())),
            "watermark": self._watermark.isoformat() if self._watermark else None,
        }
        if state != self._written_state:  # the poller calls this every few seconds: no fsync for nothing
            # fsynced, so off the event loop like every other blocking write
            await run_in_threadpool(write_state, self.directory / STATE_FILE, state)
            self._written_state = state
