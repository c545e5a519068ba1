"""The 2D pipeline on the bundled slice of the real Intel log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam.eval.relations import evaluate_relations
from slam.geometry import between
from slam.io import read_carmen, read_relations
from slam.offline import run_records
from slam.session import Session, UnknownTrajectoryError


@pytest.fixture(scope="module")
def slice_run():
    data = Path(__file__).parent / "data"
    records = read_carmen(data / "intel_slice.clf.bz2")
    session, summary = run_records(records)
    return records, session, summary, read_relations(data / "intel_slice.relations")


def test_every_scan_gets_a_pose_at_its_exact_stamp(slice_run):
    records, session, summary, _ = slice_run
    stamps, poses = session.trajectory(0)
    assert summary.scans == len(records) == len(stamps)
    np.testing.assert_array_equal(stamps, [r.scan.stamp for r in records])
    assert np.all(np.isfinite(poses))
    assert summary.nodes < len(records) / 2  # keyframes, not every scan


def test_slice_relations_error_within_bound(slice_run):
    # Bound: 3 cm / 0.5 deg mean on the 68 relations inside the slice (the run gives
    # about 1.2 cm / 0.19 deg; raw odometry gives several times more).
    _, session, _, relations = slice_run
    stamps, poses = session.trajectory(0)
    score = evaluate_relations(stamps, poses, relations)
    assert score.used == 68 and score.unmatched == 0
    assert score.abs_dt_mean < 0.03
    assert score.abs_dyaw_mean < 0.5


def test_slam_beats_raw_odometry_on_the_slice(slice_run):
    records, session, _, relations = slice_run
    stamps = np.array([r.scan.stamp for r in records])
    odom = np.array([r.odom_pose for r in records])
    raw = evaluate_relations(stamps, odom, relations)
    slam = evaluate_relations(*session.trajectory(0), relations)
    assert slam.abs_dt_mean < 0.5 * raw.abs_dt_mean


def test_loop_closures_are_found_and_the_graph_is_consistent(slice_run):
    _, session, summary, _ = slice_run
    assert summary.loops_accepted > 0
    assert summary.loops_proposed >= summary.loops_verified >= summary.loops_accepted
    # after the final batch optimisation every scan-match edge is close to its measurement
    poses = session.graph.poses()
    for e in session.graph.edges:
        if e.kind.value == "scan_match":
            d = between(poses[e.i], poses[e.j]) - e.measurement
            assert np.hypot(d[0], d[1]) < 0.1


def test_unknown_trajectory_raises():
    with pytest.raises(UnknownTrajectoryError, match="trajectory 3"):
        Session().trajectory(3)
