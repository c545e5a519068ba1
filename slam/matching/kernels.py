"""Nearest-neighbour search for the 2D matchers: points binned in a uniform grid.

A matcher queries the k nearest reference points of ~200 new points a few times per
match; scipy's cKDTree costs ~50 us per call plus ~0.5 us per point there, several
times the compiled iteration itself. The grid is built once per reference (counting
sort of the points by cell, O(M + cells)) and answers a query by scanning the cells
within the search radius, compiled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

# the grid's cell side [m]: the matchers' search radii are 0.25 to 0.5 m
CELL_M = 0.5
# a reference spread so wide that the grid would exceed this many cells gets coarser cells
_MAX_CELLS = 1 << 20


@dataclass(frozen=True)
class Grid:
    """Points xy (M, 2) [m] binned in square cells of cell_m [m] from origin [m].

    Cell (a, b) (a along x, b along y; index a * rows + b) holds the points
    order[start[index] : start[index + 1]].
    """

    xy: FloatArray
    origin: FloatArray
    cell_m: float
    cols: int
    rows: int
    start: IntArray
    order: IntArray

    @classmethod
    def build(cls, xy: FloatArray, cell_m: float = CELL_M) -> Grid:
        """The grid of xy (M, 2) [m], M >= 1, with cells of cell_m [m] (or coarser)."""
        xy = np.ascontiguousarray(xy, dtype=np.float64)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        cols, rows = (int(s // cell_m) + 1 for s in hi - lo)
        while cols * rows > _MAX_CELLS:
            cell_m *= 2.0
            cols, rows = (int(s // cell_m) + 1 for s in hi - lo)
        start, order = _bin(xy, lo, cell_m, cols, rows)
        return cls(xy, lo, cell_m, cols, rows, start, order)

    def query(
        self, points: FloatArray, k: int, distance_upper_bound: float
    ) -> tuple[FloatArray, IntArray]:
        """(d, idx), each (N, k): the k nearest grid points of each point, nearest first,
        closer than distance_upper_bound [m]; missing ones are (inf, M), as cKDTree.query.
        """
        return _knn(
            self.xy,
            self.origin,
            self.cell_m,
            self.cols,
            self.rows,
            self.start,
            self.order,
            np.ascontiguousarray(points, dtype=np.float64),
            k,
            distance_upper_bound,
        )


@njit(cache=True, error_model="numpy")
def _bin(
    xy: FloatArray, origin: FloatArray, cell_m: float, cols: int, rows: int
) -> tuple[IntArray, IntArray]:
    """Counting sort of the points by cell: (start (cells + 1,), order (M,))."""
    cell = np.empty(xy.shape[0], np.intp)
    start = np.zeros(cols * rows + 1, np.intp)
    for i in range(xy.shape[0]):
        a = min(int((xy[i, 0] - origin[0]) / cell_m), cols - 1)
        b = min(int((xy[i, 1] - origin[1]) / cell_m), rows - 1)
        cell[i] = a * rows + b
        start[cell[i] + 1] += 1
    for c in range(cols * rows):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(xy.shape[0], np.intp)
    for i in range(xy.shape[0]):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    return start, order


@njit(cache=True, error_model="numpy")
def _before(d2_a: float, j_a: int, d2_b: float, j_b: int) -> bool:
    """Neighbour a ranks before b: nearer, or as near with the lower index."""
    return d2_a < d2_b or (d2_a == d2_b and j_a < j_b)


@njit(cache=True, error_model="numpy")
def _insert(d2: FloatArray, idx: IntArray, e2: float, j: int) -> None:
    """Insert neighbour (e2, j) into the sorted k best (d2, idx), dropping the last."""
    m = d2.shape[0] - 1
    while m > 0 and _before(e2, j, d2[m - 1], idx[m - 1]):
        d2[m], idx[m] = d2[m - 1], idx[m - 1]
        m -= 1
    d2[m], idx[m] = e2, j


@njit(cache=True, error_model="numpy")
def _knn(
    xy: FloatArray,
    origin: FloatArray,
    cell_m: float,
    cols: int,
    rows: int,
    start: IntArray,
    order: IntArray,
    points: FloatArray,
    k: int,
    radius_m: float,
) -> tuple[FloatArray, IntArray]:
    """Grid.query: the cells within radius_m of each point in rings around its own cell,
    nearest ring first, until the k-th best is nearer than any point of the next ring."""
    N, M = points.shape[0], xy.shape[0]
    d2 = np.full((N, k), np.inf)
    idx = np.full((N, k), M, np.intp)
    r2 = radius_m * radius_m
    for i in range(N):
        p_x, p_y = points[i, 0], points[i, 1]
        if not (np.isfinite(p_x) and np.isfinite(p_y)):
            continue  # a point that is not finite has no neighbours
        a0 = int(max(np.floor((p_x - radius_m - origin[0]) / cell_m), 0.0))
        a1 = int(min(np.floor((p_x + radius_m - origin[0]) / cell_m), cols - 1.0))
        b0 = int(max(np.floor((p_y - radius_m - origin[1]) / cell_m), 0.0))
        b1 = int(min(np.floor((p_y + radius_m - origin[1]) / cell_m), rows - 1.0))
        if a0 > a1 or b0 > b1:
            continue
        ca = int(np.floor((p_x - origin[0]) / cell_m))  # the point's own cell, maybe outside
        cb = int(np.floor((p_y - origin[1]) / cell_m))
        rings = max(ca - a0, a1 - ca, cb - b0, b1 - cb)
        for r in range(rings + 1):
            # a point of ring r lies more than r - 1 cells away (less a rounding margin)
            gap_m = (r - 1) * cell_m * (1.0 - 1e-9)
            if r > 1 and d2[i, k - 1] < gap_m * gap_m:
                break
            for a in range(max(ca - r, a0), min(ca + r, a1) + 1):
                if abs(a - ca) == r:  # a whole column of the ring
                    lo, hi, step = max(cb - r, b0), min(cb + r, b1), 1
                else:  # the ring's two cells in this column
                    lo, hi, step = cb - r, cb + r, 2 * r
                for b in range(lo, hi + 1, step):
                    if b < b0 or b > b1:
                        continue
                    c = a * rows + b
                    for s in range(start[c], start[c + 1]):
                        j = order[s]
                        e2 = (xy[j, 0] - p_x) ** 2 + (xy[j, 1] - p_y) ** 2
                        if e2 < r2 and _before(e2, j, d2[i, k - 1], idx[i, k - 1]):
                            _insert(d2[i], idx[i], e2, j)
    return np.sqrt(d2), idx
