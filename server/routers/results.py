"""What a map gives back: poses, TUM text, the graph, map images, optimize, events."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import StreamingResponse

from server.deps import MapDep, TrajectoryId
from server.maps import LiveMap, MapImages
from server.routers.common import CONFLICT, NOT_FOUND, UNAVAILABLE, Responses
from server.schemas import Graph, MapInfo, MapPoses

router = APIRouter(tags=["results"])


def _content(media_type: str, binary: bool = False) -> Responses:
    schema = {"type": "string", "format": "binary"} if binary else {"type": "string"}
    return {200: {"content": {media_type: {"schema": schema}}}}


_NO_MAP: Responses = {409: {"description": "the map has nothing to draw yet (or is too large to)"}}


@router.get("/maps/{map_name}/poses", responses=NOT_FOUND)
def get_poses(live: MapDep) -> MapPoses:
    """Optimised pose of every scan of every trajectory, world frame."""
    return live.poses()


@router.get(
    "/maps/{map_name}/trajectories/{trajectory_id}/poses.tum",
    response_class=Response,
    responses=_content("text/plain") | NOT_FOUND,
)
def get_trajectory_tum(live: MapDep, trajectory_id: TrajectoryId) -> Response:
    """`stamp x y z qx qy qz qw` per scan, readable by evo."""
    return Response(live.tum(trajectory_id), media_type="text/plain")


@router.get("/maps/{map_name}/graph", responses=NOT_FOUND)
def get_graph(live: MapDep) -> Graph:
    return live.graph()


def _image(request: Request, live: LiveMap, kind: str, media_type: str) -> Response:
    images: MapImages = live.images()
    etag = f'"{live.row.id}-{images.version}"'
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    body = {"png": images.png, "pgm": images.pgm, "yaml": images.yaml.encode()}[kind]
    return Response(body, media_type=media_type, headers=headers)


@router.get(
    "/maps/{map_name}/map.png",
    response_class=Response,
    responses=_content("image/png", binary=True) | NOT_FOUND | _NO_MAP,
)
def get_map_png(request: Request, live: MapDep) -> Response:
    return _image(request, live, "png", "image/png")


@router.get(
    "/maps/{map_name}/map.pgm",
    response_class=Response,
    responses=_content("image/x-portable-graymap", binary=True) | NOT_FOUND | _NO_MAP,
)
def get_map_pgm(request: Request, live: MapDep) -> Response:
    """The ROS map_server image (trinary P5)."""
    return _image(request, live, "pgm", "image/x-portable-graymap")


@router.get(
    "/maps/{map_name}/map.yaml",
    response_class=Response,
    responses=_content("application/yaml") | NOT_FOUND | _NO_MAP,
)
def get_map_yaml(request: Request, live: MapDep) -> Response:
    """The ROS map_server YAML beside map.pgm (image: map.pgm)."""
    return _image(request, live, "yaml", "application/yaml")


@router.post("/maps/{map_name}/optimize", responses=NOT_FOUND | CONFLICT | UNAVAILABLE)
def optimize_map(live: MapDep) -> MapInfo:
    """Full batch Levenberg-Marquardt re-optimisation of the map's graph."""
    return live.optimize()


@router.get(
    "/maps/{map_name}/events",
    response_class=StreamingResponse,
    responses=_content("text/event-stream") | NOT_FOUND,
)
async def stream_events(live: MapDep) -> StreamingResponse:
    """Server-sent events: node_added, loop_closed, graph_optimized."""
    return StreamingResponse(
        live.events.stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
