"""slamd's library: scan matching, pose graph, loop closure, maps and evaluation.

This package never imports ``server``.
"""
