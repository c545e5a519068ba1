"""Dataset readers and writers: CARMEN logs, Freiburg relations, TUM trajectories, g2o."""

from slam.io.carmen import (
    NO_RETURN_RANGE_M,
    LaserRecord,
    iter_carmen,
    read_carmen,
    read_odometry,
)
from slam.io.g2o import G2oEdge, G2oGraph, read_g2o, write_g2o
from slam.io.relations import Relation, read_relations
from slam.io.tum import TumTrajectory, read_tum, write_tum

__all__ = [
    "NO_RETURN_RANGE_M",
    "G2oEdge",
    "G2oGraph",
    "LaserRecord",
    "Relation",
    "TumTrajectory",
    "iter_carmen",
    "read_carmen",
    "read_g2o",
    "read_odometry",
    "read_relations",
    "read_tum",
    "write_g2o",
    "write_tum",
]
