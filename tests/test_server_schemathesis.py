"""Property-based requests generated from the OpenAPI document: no input gives a 500.

Bounded: a few derandomised examples per operation, in-process (ASGI, no network). The
service holds a map "demo" with a trajectory and real scans, and most generated
requests are pointed at it, so that generated scans, trajectories and configs reach the
library instead of stopping at a 404.
"""

from __future__ import annotations

import atexit
import itertools
import shutil
import tempfile
import zlib
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, settings
from schemathesis.checks import not_a_server_error
from server_helpers import client, new_map, post_scans, slice_records

from server.app import create_app
from server.settings import Settings

# these change or stream the demo map for good; they get the generated names only
_KEEP_GENERATED_NAMES = {"delete_map", "finish_trajectory", "stream_events"}


# The schema is needed at import (parametrize); the app's lifespan (the restore) only
# starts with the first generated request, after the fixture below filled the store.
# (schemathesis.pytest.from_fixture would be neater but fails on pytest >= 9.)
DATA_DIR = Path(tempfile.mkdtemp(prefix="slamd-schemathesis-"))
atexit.register(shutil.rmtree, DATA_DIR, True)
APP = create_app(Settings(data_dir=DATA_DIR, max_body_bytes=256 * 1024))
schema = schemathesis.openapi.from_dict(APP.openapi())
schema.app = APP
schema = schema.exclude(operation_id="stream_events")  # endless by design: test_server_events


@pytest.fixture(scope="module", autouse=True)
def demo_map():
    with client(DATA_DIR) as c:  # another app on the same store, closed before the run
        new_map(c, "demo")
        post_scans(c, slice_records()[:40], "demo", batch=20)
    yield
    try:  # stop the app (its store) before the directory goes
        from schemathesis.python.asgi import shutdown_lifespans
    except ImportError:  # another schemathesis layout: the process exit stops it
        return
    shutdown_lifespans()


_next_seq = itertools.count(1000)


def _reach_the_session(body: object) -> None:
    """Nudge generated scans past the checks that the schema cannot state, so that they
    reach the library: a seq above the demo's (not a 409), a non-zero angle_increment
    (hypothesis favours 0), range_max above range_min, as many intensities as ranges."""
    scans = body.get("scans") if isinstance(body, dict) else None
    for scan in scans if isinstance(scans, list) else [body]:
        if not isinstance(scan, dict):
            continue
        if "seq" in scan:  # whatever was generated: "7" or 7.0 would be accepted too
            scan["seq"] = next(_next_seq)
        beams = scan.get("scan")
        if isinstance(beams, dict):
            ranges, intensities = beams.get("ranges"), beams.get("intensities")
            if isinstance(ranges, list) and isinstance(intensities, list):
                beams["intensities"] = (intensities * len(ranges))[: len(ranges)] or None
            if beams.get("angle_increment") == 0:
                beams["angle_increment"] = 0.0175
            lo, hi = beams.get("range_min", 0.0), beams.get("range_max")
            if isinstance(lo, int | float) and isinstance(hi, int | float) and hi <= lo:
                beams["range_max"] = abs(lo) + 10.0


@schema.parametrize()
@settings(
    max_examples=12,
    deadline=None,  # a scan match is a few ms, a map image more; the bound is the count
    derandomize=True,
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=list(HealthCheck),
)
def test_no_generated_request_is_a_server_error(case):
    op = case.operation.definition.raw.get("operationId")
    params = case.path_parameters or {}
    if op not in _KEEP_GENERATED_NAMES and "map_name" in params:
        # three in four requests go to the demo map (deterministic in the case)
        if zlib.crc32(repr((params, case.query)).encode()) % 4:
            params["map_name"] = "demo"
            if "trajectory_id" in params:
                params["trajectory_id"] = 0
            _reach_the_session(case.body)
    case.call_and_validate(checks=[not_a_server_error])
