"""A map's in-memory state: one Session plus what the API knows about its trajectories.

Every change is a command (start a trajectory, add scans, optimize, finish) that first
checks everything that can fail on the request's data, then applies it, and returns the
event row that records it. The live service stores that row before replying; a restore
or an import feeds the stored rows back through the same commands, so a replayed map is
the live one (the library is deterministic: same calls, same floats).

Not thread-safe: the owner (server.maps.LiveMap) holds the map's lock.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np
from pydantic import BaseModel

from server import convert
from server.errors import Conflict, Loc, NotFound
from server.metrics import TimedMatcher
from server.schemas import (
    MapInfo,
    ScanIn,
    ScanReply,
    TrajectoryCreate,
    TrajectoryInfo,
)
from server.store import EventRow
from slam.config import SlamConfig
from slam.scan import LaserScan
from slam.session import ScanUpdate, Session

log = logging.getLogger(__name__)

TRAJECTORY_STARTED = "trajectory_started"
SCAN = "scan"
OPTIMIZE = "optimize"
TRAJECTORY_FINISHED = "trajectory_finished"


def canonical_json(model: BaseModel) -> str:
    """The request as stored: sorted keys, no spaces, defaults filled in, standard JSON."""
    return json.dumps(
        model.model_dump(mode="json"), sort_keys=True, separators=(",", ":"), allow_nan=False
    )


def utc(unix_s: float) -> datetime:
    return datetime.fromtimestamp(unix_s, UTC)


@dataclass
class TrajectoryState:
    id: int
    robot: str
    started_at: float
    finished: bool = False
    scans: int = 0
    keyframes: int = 0
    last_seq: int | None = None
    digests: dict[int, bytes] = field(default_factory=dict)  # seq -> sha256 of the request

    def info(self) -> TrajectoryInfo:
        return TrajectoryInfo(
            id=self.id,
            robot=self.robot,
            finished=self.finished,
            scans=self.scans,
            keyframes=self.keyframes,
            last_seq=self.last_seq,
            started_at=utc(self.started_at),
        )


@dataclass(frozen=True)
class NewScan:
    body: ScanIn
    scan: LaserScan
    request: str  # canonical JSON
    digest: bytes  # its sha256
    loc: Loc


@dataclass(frozen=True)
class RepeatedScan:
    """A retry of an accepted scan; ``in_batch`` is the index of its first copy in this
    batch when that copy is new too."""

    seq: int
    in_batch: int | None


PlannedScan = NewScan | RepeatedScan


@dataclass(frozen=True)
class AppliedScan:
    index: int  # in the batch
    reply: ScanReply | None  # None when replayed with the stored reply
    update: ScanUpdate
    update_s: float
    match_s: list[float]
    row: EventRow


class ScanFailed(Exception):
    """The session raised on a scan that passed every check; it may be half-applied."""

    def __init__(self, loc: Loc, cause: Exception) -> None:
        super().__init__(f"{type(cause).__name__}: {cause}")
        self.loc = loc
        self.cause = cause


class MapState:
    def __init__(self, config: SlamConfig) -> None:
        self.config = config
        self.session = Session(config)
        self.matcher = TimedMatcher(self.session.matcher)
        self.session.matcher = self.matcher
        self.trajectories: dict[int, TrajectoryState] = {}
        self.node_trajectory: dict[int, int] = {}
        self.next_event = 0
        self.version = 0  # bumped by every change; keys caches of derived results

    # ------------------------------------------------------------------ reading
    def trajectory(self, tid: int) -> TrajectoryState:
        try:
            return self.trajectories[tid]
        except KeyError:
            raise NotFound(f"trajectory {tid} does not exist") from None

    def info(self, name: str, dimension: int, created_at: float) -> MapInfo:
        s = self.session
        return MapInfo(
            name=name,
            dimension=dimension,
            config=self.config,
            created_at=utc(created_at),
            trajectories=len(self.trajectories),
            nodes=s.stats.nodes,
            scans=s.stats.scans,
            loop_closures=s.stats.loops_accepted,
            edges=len(s.graph.edges),
        )

    # ----------------------------------------------------------------- commands
    def start_trajectory(
        self, body: TrajectoryCreate, now: float
    ) -> tuple[TrajectoryInfo, EventRow]:
        p, P = body.initial_pose, body.initial_covariance
        tid = self.session.start_trajectory(
            None if p is None else (p.x, p.y, p.theta), None if P is None else np.array(P)
        )
        traj = TrajectoryState(tid, body.robot, now)
        self.trajectories[tid] = traj
        info = traj.info()
        row = self._row(TRAJECTORY_STARTED, tid, None, canonical_json(body), info, now)
        return info, row

    def finish_trajectory(self, tid: int, now: float) -> tuple[TrajectoryInfo, EventRow | None]:
        traj = self.trajectory(tid)
        if traj.finished:
            return traj.info(), None  # idempotent: nothing to record
        traj.finished = True
        info = traj.info()
        return info, self._row(TRAJECTORY_FINISHED, tid, None, None, None, now)

    def optimize(self, now: float) -> EventRow:
        self.session.optimize()
        return self._row(OPTIMIZE, None, None, None, None, now)

    def plan_scans(
        self, tid: int, scans: Sequence[ScanIn], loc: Loc = ("body",), batch: bool = False
    ) -> list[PlannedScan]:
        """Check a request's scans in order without touching the session.

        A seq already accepted with the same content is a retry; with other content, or
        a new seq not above the last accepted, a 409; a finished trajectory takes no new
        scan (a retry still gets its reply). Every new scan is built as a LaserScan here,
        which is all the library checks on its input, so add_scan should not fail.
        """
        traj = self.trajectory(tid)
        last = traj.last_seq
        fresh: dict[int, tuple[int, bytes]] = {}  # seq -> (index, digest) new in this batch
        plan: list[PlannedScan] = []
        for k, body in enumerate(scans):
            where = loc + ("scans", k) if batch else loc
            request = canonical_json(body)
            digest = hashlib.sha256(request.encode()).digest()
            first = fresh.get(body.seq)
            known = traj.digests.get(body.seq) if first is None else first[1]
            if known is not None:
                if known != digest:
                    raise Conflict(
                        f"{_dotted(where)}: seq {body.seq} of trajectory {tid} was already "
                        "accepted with different content"
                    )
                plan.append(RepeatedScan(body.seq, None if first is None else first[0]))
                continue
            if last is not None and body.seq <= last:
                raise Conflict(
                    f"{_dotted(where)}: seq {body.seq} is not above the last accepted seq "
                    f"{last} of trajectory {tid}; sequence numbers must increase"
                )
            if traj.finished:
                raise Conflict(f"trajectory {tid} is finished and takes no new scans")
            plan.append(NewScan(body, convert.laser_scan(body, where), request, digest, where))
            fresh[body.seq] = (k, digest)
            last = body.seq
        return plan

    def apply_scans(
        self,
        tid: int,
        plan: Sequence[PlannedScan],
        now: float,
        stored_replies: Sequence[str | None] | None = None,
    ) -> list[AppliedScan]:
        """Run the new scans through the session, in order.

        With stored_replies (a replay), replies are not recomputed: the stored one goes in
        the row. Raises ScanFailed if the session raises; the state is then unusable.
        """
        traj = self.trajectory(tid)
        out: list[AppliedScan] = []
        for k, item in enumerate(plan):
            if not isinstance(item, NewScan):
                continue
            self.matcher.take()
            t0 = time.perf_counter()
            try:
                update = self.session.add_scan(
                    tid, item.scan, convert.odometry(item.body), convert.laser_offset(item.body)
                )
                update_s = time.perf_counter() - t0
                stored = None if stored_replies is None else stored_replies[k]
                reply = None
                if stored is None:
                    reply = convert.scan_reply(self.session, item.body.seq, update)
            except Exception as exc:  # the session may be half-updated: caller rebuilds
                raise ScanFailed(item.loc, exc) from exc
            traj.scans += 1
            traj.keyframes += int(update.is_keyframe)
            traj.last_seq = item.body.seq
            traj.digests[item.body.seq] = item.digest
            if update.is_keyframe:
                self.node_trajectory[update.node_id] = tid
            reply_json = stored if stored is not None else _json(reply)
            row = self._row(SCAN, tid, item.body.seq, item.request, reply_json, now)
            out.append(AppliedScan(k, reply, update, update_s, self.matcher.take(), row))
        return out

    # ------------------------------------------------------------------- replay
    @classmethod
    def replay(cls, config: SlamConfig, events: Iterable[EventRow]) -> tuple[MapState, int]:
        """The state a log leads to, and how many stored replies the replay contradicts
        (0 unless the library changed since they were recorded)."""
        state = cls(config)
        mismatches = 0
        for e in events:
            if e.seq != state.next_event:
                raise ValueError(
                    f"event log has a gap: expected event {state.next_event}, got {e.seq}"
                )
            _, agrees = state.apply_event(e.kind, e.trajectory, e.request, e.created_at, e.reply)
            mismatches += int(not agrees)
        return state, mismatches

    def apply_event(
        self,
        kind: str,
        trajectory: int | None,
        request: str | None,
        created_at: float,
        stored_reply: str | None = None,
    ) -> tuple[EventRow | None, bool]:
        """Apply one logged event (a restore or an import): the row it makes (None for a
        repeated finish) and whether it agrees with stored_reply (True when none).

        Raises pydantic's ValidationError, the service's errors or ValueError on a
        malformed event, ScanFailed if the session raises.
        """
        if kind == TRAJECTORY_STARTED:
            info, row = self.start_trajectory(
                TrajectoryCreate.model_validate_json(request or "null"), created_at
            )
            if trajectory is not None and info.id != trajectory:
                raise ValueError(f"trajectory_started: id {info.id}, the log says {trajectory}")
            return row, True
        if kind == OPTIMIZE:
            return self.optimize(created_at), True
        if trajectory is None:
            raise ValueError(f"{kind} event without a trajectory")
        if kind == TRAJECTORY_FINISHED:
            return self.finish_trajectory(trajectory, created_at)[1], True
        if kind != SCAN:
            raise ValueError(f"unknown event kind {kind!r}")
        body = ScanIn.model_validate_json(request or "null")
        plan = self.plan_scans(trajectory, [body])
        if not isinstance(plan[0], NewScan):
            raise ValueError(f"scan seq {body.seq} of trajectory {trajectory} appears twice")
        (applied,) = self.apply_scans(trajectory, plan, created_at, [stored_reply])
        agrees = stored_reply is None or _agrees(stored_reply, applied.update)
        return applied.row, agrees

    # ------------------------------------------------------------------ helpers
    def _row(
        self,
        kind: str,
        tid: int | None,
        scan_seq: int | None,
        request: str | None,
        reply: BaseModel | str | None,
        now: float,
    ) -> EventRow:
        row = EventRow(
            seq=self.next_event,
            kind=kind,
            trajectory=tid,
            scan_seq=scan_seq,
            request=request,
            reply=reply if reply is None or isinstance(reply, str) else _json(reply),
            created_at=now,
        )
        self.next_event += 1
        self.version += 1
        return row


def _json(model: BaseModel | None) -> str:
    assert model is not None
    return model.model_dump_json(by_alias=True)


def _dotted(loc: Loc) -> str:
    return ".".join(str(p) for p in loc)


def _agrees(stored_reply: str, update: ScanUpdate) -> bool:
    """Whether a replayed scan landed where the stored reply says it did (exactly)."""
    r: dict[str, Any] = json.loads(stored_reply)
    p = r["pose"]
    return bool(
        r["node_id"] == update.node_id
        and r["keyframe"] == update.is_keyframe
        and (p["x"], p["y"], p["theta"]) == tuple(float(v) for v in update.pose)
    )
