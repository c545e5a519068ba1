"""One router per resource: maps, trajectories, scans, results, health."""
