"""The adapter registry: upload (JSON with base64 files, or multipart), list, get, download, delete;
what serves at each site: activate / deactivate, canaries (start, outcomes, promote or roll back by
hand). The site map survives a restart."""

from __future__ import annotations

from typing import Annotated

from fastapi import File, Form, Query, UploadFile
from fastapi.responses import FileResponse, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from expres.schemas.defaults import DEFAULT_SITE
from expres.schemas.jobs import (
    ActiveAdapter,
    Adapter,
    AdapterMetadata,
    AdapterUpload,
    CanaryOutcome,
    CanaryStart,
    DeactivateRequest,
    SiteAdapters,
    SiteMap,
)
from expres.services.common.auth import CurrentCaller, admits
from expres.services.common.encoding import decode_base64
from expres.services.common.errors import STORAGE_FULL, declared
from expres.services.common.exceptions import InvalidInputError
from expres.services.common.routing import api_router
from expres.services.memory.adapter_registry import unknown_adapter
from expres.services.memory.api.deps import Adapters

router = api_router(prefix="/v1/adapters", tags=["adapters"])


@router.post(
    "",
    status_code=201,
    response_model=Adapter,
    summary="Upload an adapter: metadata + base64 files.",
    responses=declared(
        {
            409: "An adapter with this id already exists.",
            **STORAGE_FULL,
        }
    ),
)
@admits("service", audit=True)
def upload_adapter(request: AdapterUpload, registry: Adapters) -> Adapter:
    files: dict[str, bytes] = {}
    for name, encoded in request.files.items():
        files[name] = decode_base64(encoded, f"files.{name}")
    return registry.create(request.metadata, files)


@router.post(
    "/multipart",
    status_code=201,
    response_model=Adapter,
    summary="Upload an adapter as multipart/form-data: `metadata` (JSON text) and the `files`.",
    responses=declared(
        {
            400: "The body is not valid multipart/form-data.",
            409: "An adapter with this id already exists.",
            **STORAGE_FULL,
        }
    ),
)
@admits("service", audit=True)
async def upload_adapter_multipart(
    registry: Adapters,
    metadata: Annotated[str, Form(description="AdapterMetadata as JSON")],
    files: Annotated[
        list[UploadFile], File(description="adapter_config.json, adapter_model.safetensors, ...")
    ],
) -> Adapter:
    try:
        parsed = AdapterMetadata.model_validate_json(metadata)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        raise InvalidInputError(f"metadata.{where}" if where else "metadata", first["msg"]) from exc
    contents: dict[str, bytes] = {}
    for upload in files:
        name = upload.filename or ""
        if name in contents:
            raise InvalidInputError(f"files.{name}", "given twice")
        contents[name] = await upload.read()
    return await run_in_threadpool(registry.create, parsed, contents)


SiteQuery = Annotated[str | None, Query(min_length=1, max_length=200)]


@router.get(
    "", response_model=list[Adapter], summary="Every adapter (of one site with `site`), newest first."
)
@admits("robot", "service", "operator")
def list_adapters(registry: Adapters, caller: CurrentCaller, site: SiteQuery = None) -> list[Adapter]:
    site = caller.site_for(site, "query.site")
    return [adapter for adapter in registry.list() if site is None or adapter.site == site]


@router.get(
    "/active",
    response_model=ActiveAdapter,
    summary=f"A site's active adapter (null: the base model); no `site`: {DEFAULT_SITE!r}, or the site "
    "the key is bound to.",
)
@admits("robot", "service", "operator")
def active_adapter(registry: Adapters, caller: CurrentCaller, site: SiteQuery = None) -> ActiveAdapter:
    return registry.active(caller.site_for(site, "query.site") or DEFAULT_SITE)


@router.get(
    "/sites",
    response_model=SiteMap,
    summary="What serves at every site: its active adapter, its running canary and its last decided one.",
)
@admits("robot", "service", "operator")
def site_map(registry: Adapters, caller: CurrentCaller) -> SiteMap:
    sites = registry.site_map()
    return SiteMap(sites=[entry for entry in sites.sites if caller.sees(entry.site)])


@router.post(
    "/deactivate",
    response_model=ActiveAdapter,
    summary="Serve the base model at one site (`site`), or at every site (no body or `site` null).",
)
@admits("service", "operator", audit=True)
def deactivate_adapter(registry: Adapters, request: DeactivateRequest | None = None) -> ActiveAdapter:
    return registry.deactivate(None if request is None else request.site)


@router.post(
    "/canary/outcomes",
    response_model=SiteAdapters,
    summary="Count one episode's outcome for its site's canary (once per episode); the rule decides.",
)
@admits("service")
def canary_outcome(request: CanaryOutcome, registry: Adapters) -> SiteAdapters:
    return registry.record_outcome(request)


@router.post(
    "/sites/{site}/promote",
    response_model=SiteAdapters,
    summary="End the site's canary by hand: the candidate becomes the site's active adapter.",
    responses=declared({404: "The site has no running canary."}),
)
@admits("service", "operator", audit=True)
def promote_canary(site: str, registry: Adapters) -> SiteAdapters:
    return registry.decide_by_hand(site, "promoted")


@router.post(
    "/sites/{site}/rollback",
    response_model=SiteAdapters,
    summary="End the site's canary by hand: the incumbent keeps serving.",
    responses=declared({404: "The site has no running canary."}),
)
@admits("service", "operator", audit=True)
def rollback_canary(site: str, registry: Adapters) -> SiteAdapters:
    return registry.decide_by_hand(site, "rolled_back")


@router.get(
    "/{adapter_id}",
    response_model=Adapter,
    summary="One adapter's metadata and file list.",
    responses=declared({404: "No adapter with this id."}),
)
@admits("robot", "service", "operator")
def get_adapter(adapter_id: str, registry: Adapters, caller: CurrentCaller) -> Adapter:
    adapter = registry.get(adapter_id)
    if not caller.sees(adapter.site):
        raise unknown_adapter(adapter_id)  # the answer to an id that names nothing: no hint that it exists
    return adapter


@router.get(
    "/{adapter_id}/files/{name}",
    response_class=FileResponse,
    summary="Download one file of an adapter.",
    responses={
        200: {"content": {"application/octet-stream": {}}},
        **declared({404: "No adapter with this id, or no such file in it."}),
    },
)
@admits("service", "operator")
def download_adapter_file(adapter_id: str, name: str, registry: Adapters) -> Response:
    return FileResponse(
        registry.file_path(adapter_id, name), media_type="application/octet-stream", filename=name
    )


@router.delete(
    "/{adapter_id}",
    status_code=204,
    summary="Delete an adapter (409 while it is active or a canary at its site).",
    responses=declared(
        {404: "No adapter with this id.", 409: "The adapter serves at its site: deactivate it first."}
    ),
)
@admits("operator", audit=True)
def delete_adapter(adapter_id: str, registry: Adapters) -> Response:
    registry.delete(adapter_id)
    return Response(status_code=204)


@router.post(
    "/{adapter_id}/activate",
    response_model=ActiveAdapter,
    summary="Make this adapter the active one of its site (a canary running there ends).",
    responses=declared(
        {404: "No adapter with this id.", 409: "The adapter was trained for another checkpoint or encoder."}
    ),
)
@admits("service", "operator", audit=True)
def activate_adapter(adapter_id: str, registry: Adapters) -> ActiveAdapter:
    return registry.activate(adapter_id)


@router.post(
    "/{adapter_id}/canary",
    response_model=SiteAdapters,
    summary="Start a canary: the adapter serves a share of its site's new episodes until their outcomes "
    "promote it or roll it back.",
    responses=declared(
        {404: "No adapter with this id.", 409: "The adapter is already its site's active one."}
    ),
)
@admits("service", "operator", audit=True)
def start_canary(adapter_id: str, registry: Adapters, request: CanaryStart | None = None) -> SiteAdapters:
    return registry.start_canary(adapter_id, (request or CanaryStart()).rule)
