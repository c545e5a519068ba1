"""`slamd replay` against a real `slamd serve` on loopback, with the Intel slice.

Every scan sent must be on the server exactly once (also when requests are retried
after a lost connection or a lost reply), the trajectory finished, and the summary must
carry throughput, real-time factor and latency percentiles.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from live_server import running_server, slamd_command

from server.replay import ReplayError, ServiceClient, add_replay_command, replay, scan_body
from slam.io.carmen import LaserRecord, read_carmen
from slam.scan import LaserScan

SLICE = Path(__file__).parent / "data" / "intel_slice.clf.bz2"


@pytest.fixture(scope="module")
def records() -> list[LaserRecord]:
    return read_carmen(SLICE)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("replay")
    with running_server(root / "data", root / "server.log") as url:
        yield url


def api_for(url: str, transport: httpx.BaseTransport | None = None, retries: int = 10):
    client = httpx.Client(base_url=url, timeout=30.0, transport=transport)
    return client, ServiceClient(client, retries=retries, backoff_s=0.01)


# -------------------------------------------------------------------------- bodies


def test_scan_body_sends_non_finite_ranges_as_null():
    ranges = np.array([1.0, np.nan, np.inf, -np.inf, 2.5])
    scan = LaserScan(stamp=12.25, angle_min=-1.0, angle_increment=0.5, ranges=ranges)
    record = LaserRecord(scan, np.array([1.0, 2.0, 0.5]), np.array([0.1, 0.0, 0.0]), 1, "FLASER")
    body = scan_body(record, 7)
    assert body["scan"]["ranges"] == [1.0, None, None, None, 2.5]
    assert body["seq"] == 7 and body["stamp"] == 12.25
    assert body["odometry"] == {"x": 1.0, "y": 2.0, "theta": 0.5}
    assert body["laser_offset"] == {"x": 0.1, "y": 0.0, "theta": 0.0}
    json.dumps(body, allow_nan=False)  # standard JSON


def test_scan_body_floats_round_trip_exactly(records):
    body = json.loads(json.dumps(scan_body(records[3], 3)))
    assert body["stamp"] == records[3].scan.stamp
    got = np.array([np.nan if r is None else r for r in body["scan"]["ranges"]])
    np.testing.assert_array_equal(got, records[3].scan.ranges)


def test_replay_command_options():
    parser = argparse.ArgumentParser(prog="slamd")
    add_replay_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["replay", "x.clf", "--map", "m", "--fast", "--batch", "10"])
    assert (args.map_name, args.fast, args.batch) == ("m", True, 10)
    assert args.url == "http://127.0.0.1:8000"
    args = parser.parse_args(["replay", "x.clf", "--map", "m"])
    assert (args.fast, args.rate) == (False, 1.0)
    with pytest.raises(SystemExit):
        parser.parse_args(["replay", "x.clf", "--map", "m", "--fast", "--rate", "2"])


# -------------------------------------------------------------------- end to end


def test_cli_replays_the_slice(service):
    done = subprocess.run(
        [
            *slamd_command(),
            *("replay", str(SLICE), "--url", service, "--map", "slice", "--robot", "r1"),
            *("--fast", "--limit", "120", "--quiet"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    out = done.stdout
    for figure in ("scans/s", "real-time factor", "p50", "p90", "p99"):
        assert figure in out, out
    assert "120 scans sent" in out and "finished" in out

    t = httpx.get(f"{service}/maps/slice/trajectories/0").json()
    assert (t["robot"], t["finished"], t["scans"], t["last_seq"]) == ("r1", True, 120, 119)
    poses = httpx.get(f"{service}/maps/slice/poses").json()["trajectories"]
    assert [len(p["poses"]) for p in poses] == [120]


def test_batches_reuse_an_existing_map(service, records):
    client, api = api_for(service)
    with client:
        replay(records[:120], api, "slice-batch", "r1", rate=None, batch=1)
        result = replay(records[120:200], api, "slice-batch", "r2", rate=None, batch=25)
    assert result.trajectory_id == 1  # the 409 on create reused the map
    assert (result.scans, result.server_scans, result.requests) == (80, 80, 4)
    assert result.finished and result.duplicates == 0
    info = httpx.get(f"{service}/maps/slice-batch").json()
    assert (info["scans"], info["trajectories"]) == (200, 2)


def test_rate_keeps_the_log_timing(service, records):
    client, api = api_for(service)
    rate = 5.0
    chunk = records[:20]
    done_at: list[float] = []
    t0 = time.perf_counter()
    with client:
        result = replay(
            chunk,
            api,
            "slice-rate",
            "r1",
            rate=rate,
            on_scans=lambda _n, _lat: done_at.append(time.perf_counter() - t0),
        )
    # scan k is never sent before (stamp_k - stamp_0) / rate: it can be late, not early
    due = [(r.scan.stamp - chunk[0].scan.stamp) / rate for r in chunk]
    assert all(done >= d for done, d in zip(done_at, due, strict=True))
    assert result.wall_s >= result.data_s / rate
    # and it does not dawdle: well above half speed even on a loaded machine
    assert rate / 2 < result.real_time_factor <= rate


class FlakyTransport(httpx.BaseTransport):
    """Fails scan requests on purpose: every 5th is refused before it reaches the server
    (ConnectError), every 7th reaches the server but its reply is lost (ReadTimeout)."""

    def __init__(self) -> None:
        self.inner = httpx.HTTPTransport()
        self.calls = 0
        self.refused = 0
        self.lost_replies = 0
        self.failed_before: set[int] = set()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        if not request.url.path.endswith("/scans"):
            return self.inner.handle_request(request)
        self.calls += 1
        seq = json.loads(request.content)["seq"]
        if seq not in self.failed_before and seq % 5 == 4:
            self.failed_before.add(seq)
            self.refused += 1
            raise httpx.ConnectError("refused on purpose", request=request)
        response = self.inner.handle_request(request)
        if seq not in self.failed_before and seq % 7 == 6:
            self.failed_before.add(seq)
            self.lost_replies += 1
            response.read()
            response.close()
            raise httpx.ReadTimeout("reply lost on purpose", request=request)
        return response


def test_retries_resend_the_same_seq_and_add_nothing_twice(service, records):
    flaky = FlakyTransport()
    client, api = api_for(service, transport=flaky)
    n = 60
    with client:
        result = replay(records[:n], api, "slice-flaky", "r1", rate=None)
    assert flaky.refused == 12 and flaky.lost_replies > 0
    assert result.retries == flaky.refused + flaky.lost_replies
    # a lost reply's scan was stored; its re-send is answered as a duplicate (200)
    assert result.duplicates == flaky.lost_replies
    assert (result.scans, result.server_scans) == (n, n)
    poses = httpx.get(f"{service}/maps/slice-flaky/poses").json()["trajectories"][0]
    assert len(poses["stamps"]) == n
    assert poses["stamps"] == [r.scan.stamp for r in records[:n]]


def test_summary_percentiles(service, records):
    client, api = api_for(service)
    with client:
        result = replay(records[:40], api, "slice-summary", "r1", rate=None, batch=4)
    d = result.to_dict()
    assert d["requests"] == 10
    assert 0 < d["latency_p50_ms"] <= d["latency_p90_ms"] <= d["latency_p99_ms"]
    assert d["latency_p99_ms"] <= d["latency_max_ms"] + 1e-9
    assert d["throughput_hz"] > 0 and math.isfinite(d["real_time_factor"])


def test_unreachable_service_gives_up_with_a_message(records):
    client, api = api_for(f"http://127.0.0.1:{_closed_port()}", retries=2)
    with client, pytest.raises(ReplayError, match="gave up after 3 attempts"):
        replay(records[:5], api, "m", "r1", rate=None)


def _closed_port() -> int:
    from live_server import free_port

    return free_port()
