"""Maps built from the optimised trajectory: the log-odds occupancy grid and its files."""

from slam.maps.occupancy import MapImage, OccupancyGrid, read_map_yaml

__all__ = ["MapImage", "OccupancyGrid", "read_map_yaml"]
