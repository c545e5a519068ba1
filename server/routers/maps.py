"""Maps: create, list, get, delete, export, import."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool

from server import archive
from server.deps import MapDep, RegistryDep, SettingsDep
from server.errors import NotFound
from server.routers.common import CONFLICT, NOT_FOUND, TOO_LARGE, Responses
from server.schemas import MAP_NAME_PATTERN, MapCreate, MapInfo

router = APIRouter(tags=["maps"])

_BINARY = {"schema": {"type": "string", "format": "binary"}}
_ARCHIVE: Responses = {200: {"content": {archive.MEDIA_TYPE: _BINARY}}}


@router.post("/maps", status_code=201, responses=CONFLICT | TOO_LARGE)
def create_map(body: MapCreate, registry: RegistryDep) -> MapInfo:
    return registry.create(body).info()


@router.get("/maps")
def list_maps(registry: RegistryDep) -> list[MapInfo]:
    out = []
    for live in registry.all():
        try:
            out.append(live.info())
        except NotFound:  # deleted meanwhile
            pass
    return out


@router.get("/maps/{map_name}", responses=NOT_FOUND)
def get_map(live: MapDep) -> MapInfo:
    return live.info()


@router.delete("/maps/{map_name}", status_code=204, responses=NOT_FOUND)
def delete_map(live: MapDep, registry: RegistryDep) -> Response:
    registry.delete(live.name)
    return Response(status_code=204)


@router.get(
    "/maps/{map_name}/export",
    response_class=Response,
    responses=_ARCHIVE | NOT_FOUND,
)
def export_map(live: MapDep, registry: RegistryDep) -> Response:
    """The whole map as one file (gzipped JSON lines); POST it to /maps:import."""
    data = registry.export(live.name)
    headers = {"Content-Disposition": f'attachment; filename="{live.name}.slamd.jsonl.gz"'}
    return Response(data, media_type=archive.MEDIA_TYPE, headers=headers)


@router.post(
    "/maps:import",
    status_code=201,
    responses=CONFLICT | TOO_LARGE,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {archive.MEDIA_TYPE: _BINARY},
        }
    },
)
async def import_map(
    request: Request,
    registry: RegistryDep,
    settings: SettingsDep,
    name: Annotated[
        str | None, Query(pattern=MAP_NAME_PATTERN, description="rename; the file's name if absent")
    ] = None,
) -> MapInfo:
    """A new map from a file made by export, replayed in full before it is stored."""
    data = await request.body()
    limit = 16 * settings.max_import_bytes
    live = await run_in_threadpool(registry.import_archive, data, name, limit)
    return await run_in_threadpool(live.info)
