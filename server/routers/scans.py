"""Scans of a trajectory, one per request or in batches."""

from __future__ import annotations

from fastapi import APIRouter, Response

from server.deps import MapDep, TrajectoryId
from server.routers.common import CONFLICT, NOT_FOUND, TOO_LARGE, UNAVAILABLE, Responses
from server.schemas import ScanBatch, ScanBatchReply, ScanIn, ScanReply

router = APIRouter(tags=["scans"])

_ALL_RETRIES: Responses = {200: {"model": ScanBatchReply, "description": "every scan was a retry"}}
_ERRORS = NOT_FOUND | CONFLICT | TOO_LARGE | UNAVAILABLE
_RETRY: Responses = {
    200: {"model": ScanReply, "description": "a retry: the stored reply, nothing changed"}
}


@router.post(
    "/maps/{map_name}/trajectories/{trajectory_id}/scans",
    status_code=201,
    responses=_RETRY | _ERRORS,
)
def add_scan(
    live: MapDep, trajectory_id: TrajectoryId, body: ScanIn, response: Response
) -> ScanReply:
    """Match the scan, update the graph, search loops; committed before the reply."""
    (outcome,) = live.add_scans(trajectory_id, [body])
    if not outcome.created:
        response.status_code = 200
    return outcome.reply


@router.post(
    "/maps/{map_name}/trajectories/{trajectory_id}/scans:batch",
    status_code=201,
    responses=_ALL_RETRIES | _ERRORS,
)
def add_scans_batch(
    live: MapDep, trajectory_id: TrajectoryId, body: ScanBatch, response: Response
) -> ScanBatchReply:
    """Many scans in order, accepted all or none; one commit for the batch."""
    outcomes = live.add_scans(trajectory_id, body.scans, batch=True)
    if not any(o.created for o in outcomes):
        response.status_code = 200
    return ScanBatchReply(replies=[o.reply for o in outcomes])
