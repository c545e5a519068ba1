"""Liveness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response

from server.deps import RegistryDep
from server.metrics import CONTENT_TYPE
from server.schemas import Health

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def get_health(registry: RegistryDep) -> Health:
    return Health(status="ok", maps=len(registry.all()))


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
)
async def get_metrics(registry: RegistryDep) -> Response:
    """Prometheus text format: scans accepted, match and update latency, nodes, loops."""
    return Response(registry.metrics.render(), media_type=CONTENT_TYPE)
