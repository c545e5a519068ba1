"""Maps built from the optimised trajectory: the log-odds occupancy grid and its files."""

from slam.io.map_server import MapImage, read_map_yaml
from slam.maps.occupancy import OccupancyGrid

__all__ = ["MapImage", "OccupancyGrid", "read_map_yaml"]
