"""`MemoryClient` and `AsyncMemoryClient`: every public endpoint of the memory service (port 8001).

The robot-side tools and the other services (inference, trainer) use these; each method sends the
`Call` its builder in `memory_api` / `jobs_api` makes, so both clients behave the same by construction.
"""

from __future__ import annotations

import os
from collections.abc import AsyncIterator, Iterator, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

from typing_extensions import Unpack

from expres.clients.sdk import access_api, jobs_api, memory_api, transport
from expres.clients.sdk.adapter_files import adapter_upload, prepare_directory, write_verified
from expres.clients.sdk.memory_api import ExperienceQuery
from expres.clients.sdk.transport import AsyncClientBase, SyncClientBase
from expres.schemas import defaults
from expres.schemas.auth import (
    AuditPage,
    IntrospectResponse,
    KeyCreated,
    KeyInfo,
    KeyList,
    KeyUpdate,
    Role,
)
from expres.schemas.common import HealthResponse, Page, ReadinessResponse
from expres.schemas.jobs import (
    ActiveAdapter,
    Adapter,
    AdapterMetadata,
    CanaryOutcome,
    CanaryRule,
    ClaimResponse,
    HeartbeatResponse,
    Job,
    JobCreate,
    JobProgress,
    JobState,
    SiteAdapters,
    SiteMap,
)
from expres.schemas.memory import (
    BatchRequest,
    BatchResponse,
    CycleResponse,
    DeleteResponse,
    Experience,
    ExperienceIn,
    FramesResponse,
    InsertExperiencesResponse,
    RetrieveRequest,
    RetrieveResponse,
    StatsResponse,
)

MEMORY_URL = defaults.MEMORY_URL
ExperienceItem = ExperienceIn | dict[str, Any]
Metadata = AdapterMetadata | dict[str, Any]
PathLike = str | os.PathLike[str]


def _metadata(metadata: Metadata) -> AdapterMetadata:
    return metadata if isinstance(metadata, AdapterMetadata) else AdapterMetadata.model_validate(metadata)


class MemoryClient(SyncClientBase):
    """Sync client of the memory service. `MemoryClient(base_url, api_key=..., timeout=10.0, retries=3)`
    or `MemoryClient(http_client=TestClient(app))`; use it as a context manager or call `close()`."""

    DEFAULT_BASE_URL = MEMORY_URL

    # Experiences
    def insert_experiences(
        self, items: Sequence[ExperienceItem], new_episodes: bool = False
    ) -> InsertExperiencesResponse:
        """Stores the experiences in one transaction; never retried (a retry could store them twice).
        `new_episodes`: raise `Conflict` instead if one of their episode ids is stored already."""
        return self._send(memory_api.insert_experiences(items, new_episodes))

    def get_experience(self, experience_id: int, include_embedding: bool = False) -> Experience:
        return self._send(memory_api.get_experience(experience_id, include_embedding))

    def list_experiences(self, **filters: Unpack[ExperienceQuery]) -> Page[Experience]:
        """One page; pass its `next_cursor` back as `cursor`, or use `iter_experiences`."""
        return self._send(memory_api.list_experiences(filters))

    def iter_experiences(self, **filters: Unpack[ExperienceQuery]) -> Iterator[Experience]:
        """Every matching experience, following the cursors page by page."""
        while True:
            page = self.list_experiences(**filters)
            yield from page.items
            if page.next_cursor is None:
                return
            filters["cursor"] = page.next_cursor

    def delete_experience(self, experience_id: int) -> DeleteResponse:
        return self._send(memory_api.delete_experience(experience_id))

    def delete_episode(self, episode_id: str) -> DeleteResponse:
        return self._send(memory_api.delete_episode(episode_id))

    def frames(self, ids: Sequence[int]) -> FramesResponse:
        """The stored frames of up to 256 experiences (`expres.clients.sdk.images.frame_array` makes each an array); the ids
        stored without one, or not stored, come back in `missing`."""
        return self._send(memory_api.frames(ids))

    # Retrieval, batches, cycles
    def retrieve(self, request: RetrieveRequest | None = None, **fields: Any) -> RetrieveResponse:
        """Top-k per buffer for each query: a RetrieveRequest, or its fields as keywords."""
        return self._send(memory_api.retrieve(request, **fields))

    def batches(self, request: BatchRequest | None = None, **fields: Any) -> BatchResponse:
        """Retrieval-augmented batches (anchor + successes + failures): a BatchRequest or its fields."""
        return self._send(memory_api.batches(request, **fields))

    def advance_cycle(self, expected_cycle: int | None = None) -> CycleResponse:
        return self._send(memory_api.advance_cycle(expected_cycle))

    def current_cycle(self) -> CycleResponse:
        return self._send(memory_api.current_cycle())

    def stats(self) -> StatsResponse:
        return self._send(memory_api.stats())

    def healthz(self) -> HealthResponse:
        return self._send(transport.healthz())

    def readyz(self) -> ReadinessResponse:
        return self._send(transport.readyz())

    # Jobs
    def create_job(self, request: JobCreate | None = None, **fields: Any) -> Job:
        return self._send(jobs_api.create_job(request, **fields))

    def get_job(self, job_id: str) -> Job:
        return self._send(jobs_api.get_job(job_id))

    def list_jobs(
        self,
        state: JobState | None = None,
        cursor: str | None = None,
        limit: int | None = None,
        site: str | None = None,
    ) -> Page[Job]:
        return self._send(jobs_api.list_jobs(state, cursor, limit, site))

    def claim_job(self, worker_id: str, lease_s: float = 60.0) -> Job | None:
        """The oldest queued job, now running under this worker's lease; None when the queue is empty."""
        answer: ClaimResponse = self._send(jobs_api.claim_job(worker_id, lease_s))
        return answer.job

    def heartbeat(
        self,
        job_id: str,
        worker_id: str,
        progress: JobProgress | None = None,
        metrics: dict[str, Any] | None = None,
        lease_s: float | None = None,
    ) -> HeartbeatResponse:
        """Renews the lease and reports progress; stop when the answer says `stop`."""
        return self._send(jobs_api.heartbeat(job_id, worker_id, progress, metrics, lease_s))

    def complete_job(
        self,
        job_id: str,
        worker_id: str,
        result: dict[str, Any] | None = None,
        metrics: dict[str, Any] | None = None,
    ) -> Job:
        return self._send(jobs_api.complete_job(job_id, worker_id, result, metrics))

    def fail_job(
        self,
        job_id: str,
        worker_id: str,
        error: str,
        retry: bool = False,
        metrics: dict[str, Any] | None = None,
    ) -> Job:
        return self._send(jobs_api.fail_job(job_id, worker_id, error, retry, metrics))

    def cancel_job(self, job_id: str) -> Job:
        return self._send(jobs_api.cancel_job(job_id))

    # Adapters
    def upload_adapter(self, directory: PathLike, metadata: Metadata) -> Adapter:
        """Publishes the PEFT adapter in `directory` (every top-level file) with its metadata."""
        return self._send(jobs_api.upload_adapter(adapter_upload(directory, _metadata(metadata))))

    def list_adapters(self, site: str | None = None) -> list[Adapter]:
        return self._send(jobs_api.list_adapters(site))

    def get_adapter(self, adapter_id: str) -> Adapter:
        return self._send(jobs_api.get_adapter(adapter_id))

    def download_adapter(self, adapter_id: str, dest_dir: PathLike) -> Path:
        """Writes the adapter's files into `dest_dir`, each checked against its SHA-256; returns it."""
        root = prepare_directory(dest_dir)
        for record in self.get_adapter(adapter_id).files:
            write_verified(root, record, self._send(jobs_api.adapter_file(adapter_id, record.name)))
        return root

    def delete_adapter(self, adapter_id: str) -> None:
        self._send(jobs_api.delete_adapter(adapter_id))

    def activate_adapter(self, adapter_id: str) -> ActiveAdapter:
        return self._send(jobs_api.activate_adapter(adapter_id))

    def deactivate_adapter(self, site: str | None = None) -> ActiveAdapter:
        """`site` back to the base model; None: every site."""
        return self._send(jobs_api.deactivate_adapter(site))

    def active_adapter(self, site: str = defaults.DEFAULT_SITE) -> ActiveAdapter:
        return self._send(jobs_api.active_adapter(site))

    def site_map(self) -> SiteMap:
        return self._send(jobs_api.site_map())

    def start_canary(self, adapter_id: str, rule: CanaryRule | None = None) -> SiteAdapters:
        return self._send(jobs_api.start_canary(adapter_id, rule))

    def record_canary_outcome(self, outcome: CanaryOutcome) -> SiteAdapters:
        return self._send(jobs_api.canary_outcome(outcome))

    def promote_canary(self, site: str) -> SiteAdapters:
        return self._send(jobs_api.decide_canary(site, "promoted"))

    def rollback_canary(self, site: str) -> SiteAdapters:
        return self._send(jobs_api.decide_canary(site, "rolled_back"))

    # Keys (admin) and the audit trail (operator)
    def create_key(self, name: str, role: Role, site: str | None = None) -> KeyCreated:
        """A new key with `role` (a robot's bound to `site` if given); the answer's `key` is the only
        time it is shown."""
        return self._send(access_api.create_key(name, role, site))

    def list_keys(self, include_revoked: bool = False) -> KeyList:
        return self._send(access_api.list_keys(include_revoked))

    def revoke_key(self, name: str) -> KeyInfo:
        return self._send(access_api.revoke_key(name))

    def set_key_role(self, name: str, role: Role) -> KeyInfo:
        return self._send(access_api.update_key(name, KeyUpdate(role=role)))

    def bind_key(self, name: str, site: str | None) -> KeyInfo:
        """Bind a robot key to `site` (None: unbind it, every site again)."""
        return self._send(access_api.update_key(name, KeyUpdate(site=site)))

    def update_key(self, name: str, change: KeyUpdate) -> KeyInfo:
        """Role and site at once (a bound robot key made an operator needs `site=None` with it)."""
        return self._send(access_api.update_key(name, change))

    def introspect_key(self, key: str) -> IntrospectResponse:
        return self._send(access_api.introspect_key(key))

    def audit(
        self,
        limit: int = 100,
        before: int | None = None,
        actor: str | None = None,
        path_prefix: str | None = None,
        since: datetime | None = None,
    ) -> AuditPage:
        return self._send(access_api.audit(limit, before, actor, path_prefix, since))


class AsyncMemoryClient(AsyncClientBase):
    """Async mirror of `MemoryClient`: the same methods, awaited; `async with` or `await aclose()`."""

    DEFAULT_BASE_URL = MEMORY_URL

    async def insert_experiences(
        self, items: Sequence[ExperienceItem], new_episodes: bool = False
    ) -> InsertExperiencesResponse:
        return await self._send(memory_api.insert_experiences(items, new_episodes))

    async def get_experience(self, experience_id: int, include_embedding: bool = False) -> Experience:
        return await self._send(memory_api.get_experience(experience_id, include_embedding))

    async def list_experiences(self, **filters: Unpack[ExperienceQuery]) -> Page[Experience]:
        return await self._send(memory_api.list_experiences(filters))

    async def iter_experiences(self, **filters: Unpack[ExperienceQuery]) -> AsyncIterator[Experience]:
        while True:
            page = await self.list_experiences(**filters)
            for item in page.items:
                yield item
            if page.next_cursor is None:
                return
            filters["cursor"] = page.next_cursor

    async def delete_experience(self, experience_id: int) -> DeleteResponse:
        return await self._send(memory_api.delete_experience(experience_id))

    async def delete_episode(self, episode_id: str) -> DeleteResponse:
        return await self._send(memory_api.delete_episode(episode_id))

    async def frames(self, ids: Sequence[int]) -> FramesResponse:
        return await self._send(memory_api.frames(ids))

    async def retrieve(self, request: RetrieveRequest | None = None, **fields: Any) -> RetrieveResponse:
        return await self._send(memory_api.retrieve(request, **fields))

    async def batches(self, request: BatchRequest | None = None, **fields: Any) -> BatchResponse:
        return await self._send(memory_api.batches(request, **fields))

    async def advance_cycle(self, expected_cycle: int | None = None) -> CycleResponse:
        return await self._send(memory_api.advance_cycle(expected_cycle))

    async def current_cycle(self) -> CycleResponse:
        return await self._send(memory_api.current_cycle())

    async def stats(self) -> StatsResponse:
        return await self._send(memory_api.stats())

    async def healthz(self) -> HealthResponse:
        return await self._send(transport.healthz())

    async def readyz(self) -> ReadinessResponse:
        return await self._send(transport.readyz())

    async def create_job(self, request: JobCreate | None = None, **fields: Any) -> Job:
        return await self._send(jobs_api.create_job(request, **fields))

    async def get_job(self, job_id: str) -> Job:
        return await self._send(jobs_api.get_job(job_id))

    async def list_jobs(
        self,
        state: JobState | None = None,
        cursor: str | None = None,
        limit: int | None = None,
        site: str | None = None,
    ) -> Page[Job]:
        return await self._send(jobs_api.list_jobs(state, cursor, limit, site))

    async def claim_job(self, worker_id: str, lease_s: float = 60.0) -> Job | None:
        answer: ClaimResponse = await self._send(jobs_api.claim_job(worker_id, lease_s))
        return answer.job

    async def heartbeat(
        self,
        job_id: str,
        worker_id: str,
        progress: JobProgress | None = None,
        metrics: dict[str, Any] | None = None,
        lease_s: float | None = None,
    ) -> HeartbeatResponse:
        return await self._send(jobs_api.heartbeat(job_id, worker_id, progress, metrics, lease_s))

    async def complete_job(
        self,
        job_id: str,
        worker_id: str,
        result: dict[str, Any] | None = None,
        metrics: dict[str, Any] | None = None,
    ) -> Job:
        return await self._send(jobs_api.complete_job(job_id, worker_id, result, metrics))

    async def fail_job(
        self,
        job_id: str,
        worker_id: str,
        error: str,
        retry: bool = False,
        metrics: dict[str, Any] | None = None,
    ) -> Job:
        return await self._send(jobs_api.fail_job(job_id, worker_id, error, retry, metrics))

    async def cancel_job(self, job_id: str) -> Job:
        return await self._send(jobs_api.cancel_job(job_id))

    async def upload_adapter(self, directory: PathLike, metadata: Metadata) -> Adapter:
        return await self._send(jobs_api.upload_adapter(adapter_upload(directory, _metadata(metadata))))

    async def list_adapters(self, site: str | None = None) -> list[Adapter]:
        return await self._send(jobs_api.list_adapters(site))

    async def get_adapter(self, adapter_id: str) -> Adapter:
        return await self._send(jobs_api.get_adapter(adapter_id))

    async def download_adapter(self, adapter_id: str, dest_dir: PathLike) -> Path:
        root = prepare_directory(dest_dir)
        for record in (await self.get_adapter(adapter_id)).files:
            write_verified(root, record, await self._send(jobs_api.adapter_file(adapter_id, record.name)))
        return root

    async def delete_adapter(self, adapter_id: str) -> None:
        await self._send(jobs_api.delete_adapter(adapter_id))

    async def activate_adapter(self, adapter_id: str) -> ActiveAdapter:
        return await self._send(jobs_api.activate_adapter(adapter_id))

    async def deactivate_adapter(self, site: str | None = None) -> ActiveAdapter:
        return await self._send(jobs_api.deactivate_adapter(site))

    async def active_adapter(self, site: str = defaults.DEFAULT_SITE) -> ActiveAdapter:
        return await self._send(jobs_api.active_adapter(site))

    async def site_map(self) -> SiteMap:
        return await self._send(jobs_api.site_map())

    async def start_canary(self, adapter_id: str, rule: CanaryRule | None = None) -> SiteAdapters:
        return await self._send(jobs_api.start_canary(adapter_id, rule))

    async def record_canary_outcome(self, outcome: CanaryOutcome) -> SiteAdapters:
        return await self._send(jobs_api.canary_outcome(outcome))

    async def promote_canary(self, site: str) -> SiteAdapters:
        return await self._send(jobs_api.decide_canary(site, "promoted"))

    async def rollback_canary(self, site: str) -> SiteAdapters:
        return await self._send(jobs_api.decide_canary(site, "rolled_back"))

    async def create_key(self, name: str, role: Role, site: str | None = None) -> KeyCreated:
        return await self._send(access_api.create_key(name, role, site))

    async def list_keys(self, include_revoked: bool = False) -> KeyList:
        return await self._send(access_api.list_keys(include_revoked))

    async def revoke_key(self, name: str) -> KeyInfo:
        return await self._send(access_api.revoke_key(name))

    async def set_key_role(self, name: str, role: Role) -> KeyInfo:
        return await self._send(access_api.update_key(name, KeyUpdate(role=role)))

    async def bind_key(self, name: str, site: str | None) -> KeyInfo:
        return await self._send(access_api.update_key(name, KeyUpdate(site=site)))

    async def update_key(self, name: str, change: KeyUpdate) -> KeyInfo:
        return await self._send(access_api.update_key(name, change))

    async def introspect_key(self, key: str) -> IntrospectResponse:
        return await self._send(access_api.introspect_key(key))

    async def audit(
        self,
        limit: int = 100,
        before: int | None = None,
        actor: str | None = None,
        path_prefix: str | None = None,
        since: datetime | None = None,
    ) -> AuditPage:
        return await self._send(access_api.audit(limit, before, actor, path_prefix, since))
