"""Log-odds occupancy grid built by ray casting laser scans, exported as a ROS map.

Each valid beam (LaserScan.valid_mask(max_range_m)) casts a ray from the sensor to its
endpoint. Per scan, as in Cartographer's probability-grid range inserter:

* the endpoint cell of every beam gets one hit update, L += log_odds_hit;
* every other cell the segment passes through (an exact supercover traversal, i.e.
  every cell whose interior the segment crosses, found from its grid-line crossings)
  gets one miss update, L -= log_odds_miss, however many rays of the scan cross it;
* a cell that is both hit and crossed in one scan gets only the hit, so an endpoint
  is never cleared by its own ray (nor by its neighbours' rays);
* L is clamped to [log_odds_min, log_odds_max].

No-return beams (NaN, inf, <= 0, < range_min, >= range_max or >= max_range_m) are
skipped, not cleared along max_range_m: a CARMEN/SICK "no return" reading is also what
glass, black surfaces and dropped packets give, so clearing along it erases real walls.

Cells never observed are unknown: NaN in ``log_odds`` and ``probabilities()``.

Cell (row i, column j) of the arrays covers x in [x0 + j res, x0 + (j+1) res) and
y in [y0 + i res, y0 + (i+1) res), (x0, y0) = ``origin_xy``: row 0 is the *lowest* y.
Image exports (PGM, PNG, ``to_image``) are flipped so that row 0 is the *top* (max y),
as ROS map_server expects; the YAML origin is then the world pose of the lower-left
pixel.
"""

from __future__ import annotations

import io
import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from slam.config import GridConfig
from slam.errors import ConfigError, MapError, ParseError, ScanError
from slam.geometry import Array
from slam.scan import LaserScan

log = logging.getLogger(__name__)

# map_server / map_saver trinary pixel values (negate 0)
OCCUPIED_PIXEL = 0
FREE_PIXEL = 254
UNKNOWN_PIXEL = 205

# cells kept free around the traversed box, so that rounding in the traversal can never
# step outside the array
_MARGIN_CELLS = 2


class OccupancyGrid:
    """A growing log-odds occupancy grid.

    resolution_m: cell side [m]. log_odds_hit / log_odds_miss (> 0): added on a hit,
    subtracted on a miss. log_odds_min < 0 < log_odds_max: clamp. max_range_m: beams at
    or beyond it are skipped [m]. max_cells: the grid refuses to grow beyond this many
    cells (a diverged trajectory would otherwise ask for gigabytes).

    Log-odds are float32. Not thread-safe: integration reuses internal buffers.
    """

    def __init__(
        self,
        resolution_m: float = 0.05,
        log_odds_hit: float = 0.85,
        log_odds_miss: float = 0.4,
        log_odds_min: float = -2.0,
        log_odds_max: float = 3.5,
        max_range_m: float = 30.0,
        *,
        max_cells: int = 400_000_000,
    ) -> None:
        if not (np.isfinite(resolution_m) and resolution_m > 0):
            raise ConfigError(f"grid: resolution_m must be > 0, got {resolution_m}")
        if not (log_odds_hit > 0 and log_odds_miss > 0):
            raise ConfigError(
                f"grid: log_odds_hit ({log_odds_hit}) and log_odds_miss ({log_odds_miss}) "
                "must be > 0"
            )
        if not (log_odds_min < 0 < log_odds_max):
            raise ConfigError(
                f"grid: need log_odds_min < 0 < log_odds_max, got {log_odds_min}, {log_odds_max}"
            )
        if not max_range_m > 0:
            raise ConfigError(f"grid: max_range_m must be > 0, got {max_range_m}")
        self.resolution_m = float(resolution_m)
        self.log_odds_hit = float(log_odds_hit)
        self.log_odds_miss = float(log_odds_miss)
        self.log_odds_min = float(log_odds_min)
        self.log_odds_max = float(log_odds_max)
        self.max_range_m = float(max_range_m)
        self.max_cells = int(max_cells)
        # global cell index of array element [0, 0]: (row = iy, column = ix)
        self._iy0 = 0
        self._ix0 = 0
        self._L: NDArray[np.float32] = np.full((0, 0), np.nan, dtype=np.float32)
        self.scans_integrated = 0
        self._caster = _RayCaster()
        self._values = np.empty(0, dtype=np.float32)

    # ---------------------------------------------------------------- construction

    @classmethod
    def from_config(cls, config: GridConfig) -> OccupancyGrid:
        """An empty grid with the numbers of a GridConfig (thresholds are for export)."""
        return cls(
            resolution_m=config.resolution_m,
            log_odds_hit=config.log_odds_hit,
            log_odds_miss=config.log_odds_miss,
            log_odds_min=config.log_odds_min,
            log_odds_max=config.log_odds_max,
            max_range_m=config.max_range_m,
        )

    @classmethod
    def build(
        cls,
        scans_with_poses: Iterable[tuple[LaserScan, ArrayLike]],
        resolution_m: float = 0.05,
        log_odds_hit: float = 0.85,
        log_odds_miss: float = 0.4,
        log_odds_min: float = -2.0,
        log_odds_max: float = 3.5,
        max_range_m: float = 30.0,
    ) -> OccupancyGrid:
        """A grid of (scan, T_world_laser (3,)) pairs: one pass for the bounds, one to integrate."""
        grid = cls(
            resolution_m, log_odds_hit, log_odds_miss, log_odds_min, log_odds_max, max_range_m
        )
        return grid.integrate_all(scans_with_poses)

    # ---------------------------------------------------------------- geometry

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W): rows (y) by columns (x)."""
        return (int(self._L.shape[0]), int(self._L.shape[1]))

    @property
    def origin_xy(self) -> Array:
        """(2,) world position of the lower-left corner of cell [0, 0] [m]."""
        return np.array([self._ix0, self._iy0], dtype=np.float64) * self.resolution_m

    @property
    def log_odds(self) -> NDArray[np.float32]:
        """(H, W) read-only log-odds, row 0 = lowest y; NaN where never observed."""
        view = self._L.view()
        view.flags.writeable = False
        return view

    def world_to_cell(self, xy_world: ArrayLike) -> NDArray[np.intp]:
        """(N, 2) world points [m] -> (N, 2) (row, column) array indices (may lie outside)."""
        xy = np.asarray(xy_world, dtype=np.float64).reshape(-1, 2)
        g = np.floor(xy / self.resolution_m).astype(np.intp)
        return np.column_stack((g[:, 1] - self._iy0, g[:, 0] - self._ix0))

    def cell_centers(self, rows: ArrayLike, cols: ArrayLike) -> Array:
        """(N, 2) world centres [m] of the cells (rows[k], cols[k])."""
        r = np.asarray(rows, dtype=np.float64).ravel()
        c = np.asarray(cols, dtype=np.float64).ravel()
        return np.column_stack(
            ((c + self._ix0 + 0.5) * self.resolution_m, (r + self._iy0 + 0.5) * self.resolution_m)
        )

    def reserve(self, min_xy: ArrayLike, max_xy: ArrayLike) -> None:
        """Grow the grid (never shrink it) to cover the box [min_xy, max_xy] [m]."""
        lo = np.floor(np.asarray(min_xy, dtype=np.float64) / self.resolution_m)
        hi = np.floor(np.asarray(max_xy, dtype=np.float64) / self.resolution_m)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ScanError(f"grid: cannot reserve a non-finite box {min_xy} .. {max_xy}")
        self._reserve_cells(int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]), slack=False)

    def _reserve_cells(self, ix_lo: int, iy_lo: int, ix_hi: int, iy_hi: int, slack: bool) -> None:
        """Make the global cells [ix_lo, ix_hi] x [iy_lo, iy_hi] (inclusive) plus a margin fit.

        With slack, a growing side grows by at least a quarter of the grid as well, so that
        a trajectory that keeps exploring costs amortised O(1) copies per scan.
        """
        ix_lo -= _MARGIN_CELLS
        iy_lo -= _MARGIN_CELLS
        ix_hi += _MARGIN_CELLS
        iy_hi += _MARGIN_CELLS
        H, W = self._L.shape
        if H == 0:
            new_iy0, new_ix0, new_iy1, new_ix1 = iy_lo, ix_lo, iy_hi + 1, ix_hi + 1
        else:
            old_iy1, old_ix1 = self._iy0 + H, self._ix0 + W
            if self._ix0 <= ix_lo and self._iy0 <= iy_lo and ix_hi < old_ix1 and iy_hi < old_iy1:
                return
            pad_x = max(W // 4, 32) if slack else 0
            pad_y = max(H // 4, 32) if slack else 0
            new_ix0 = ix_lo - pad_x if ix_lo < self._ix0 else self._ix0
            new_iy0 = iy_lo - pad_y if iy_lo < self._iy0 else self._iy0
            new_ix1 = ix_hi + 1 + pad_x if ix_hi >= old_ix1 else old_ix1
            new_iy1 = iy_hi + 1 + pad_y if iy_hi >= old_iy1 else old_iy1
        new_H, new_W = new_iy1 - new_iy0, new_ix1 - new_ix0
        if new_H * new_W > self.max_cells:
            raise ConfigError(
                f"grid: covering x in [{new_ix0 * self.resolution_m:.1f}, "
                f"{new_ix1 * self.resolution_m:.1f}] m, y in [{new_iy0 * self.resolution_m:.1f}, "
                f"{new_iy1 * self.resolution_m:.1f}] m needs {new_H} x {new_W} cells, more than "
                f"max_cells = {self.max_cells}; raise resolution_m or max_cells"
            )
        grown = np.full((new_H, new_W), np.nan, dtype=np.float32)
        if H:
            r0, c0 = self._iy0 - new_iy0, self._ix0 - new_ix0
            grown[r0 : r0 + H, c0 : c0 + W] = self._L
        log.debug("grid: %d x %d -> %d x %d cells", H, W, new_H, new_W)
        self._L, self._iy0, self._ix0 = grown, new_iy0, new_ix0

    # ---------------------------------------------------------------- integration

    def endpoints(self, scan: LaserScan, T_world_laser: ArrayLike) -> Array:
        """(N, 2) world endpoints [m] of the beams this grid uses (valid, < max_range_m)."""
        T = _as_pose(T_world_laser)
        mask = scan.valid_mask(self.max_range_m)
        r = scan.ranges[mask]
        phi = scan.angles[mask] + T[2]
        return np.column_stack((T[0] + r * np.cos(phi), T[1] + r * np.sin(phi)))

    def integrate(self, scan: LaserScan, T_world_laser: ArrayLike) -> None:
        """Ray-cast one scan taken with the laser at T_world_laser (x, y, theta) [m, m, rad]."""
        T = _as_pose(T_world_laser)
        self.integrate_endpoints(T[:2], self.endpoints(scan, T))

    def integrate_all(
        self, scans_with_poses: Iterable[tuple[LaserScan, ArrayLike]]
    ) -> OccupancyGrid:
        """Integrate (scan, T_world_laser) pairs, after one pass that sizes the grid; self."""
        rays = [(_as_pose(T)[:2], self.endpoints(scan, T)) for scan, T in scans_with_poses]
        if rays:
            lo = np.min([np.vstack((o, e)).min(axis=0) for o, e in rays], axis=0)
            hi = np.max([np.vstack((o, e)).max(axis=0) for o, e in rays], axis=0)
            self.reserve(lo, hi)
        for origin, ends in rays:
            self.integrate_endpoints(origin, ends)
        log.debug("grid: integrated %d scans into %d x %d cells", len(rays), *self.shape)
        return self

    def integrate_endpoints(self, origin_xy: ArrayLike, endpoints_xy: ArrayLike) -> None:
        """Ray-cast beams from origin_xy (2,) to each row of endpoints_xy (N, 2), world [m].

        One scan's worth: each cell gets at most one update, hits over misses.
        """
        o = np.asarray(origin_xy, dtype=np.float64).reshape(2)
        e = np.asarray(endpoints_xy, dtype=np.float64).reshape(-1, 2)
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(e))):
            raise ScanError("grid: ray origin and endpoints must be finite")
        self.scans_integrated += 1
        if e.shape[0] == 0:
            return
        # continuous global cell coordinates (x, y) / res; the cell is their floor
        s_cell = o / self.resolution_m
        e_cell = e / self.resolution_m
        s_idx = np.floor(s_cell)
        e_idx = np.floor(e_cell)
        lo = np.minimum(e_idx.min(axis=0), s_idx)
        hi = np.maximum(e_idx.max(axis=0), s_idx)
        self._reserve_cells(int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]), slack=True)

        W = self._L.shape[1]
        flat_L = self._L.reshape(-1)
        sensor_flat = int(s_idx[1] - self._iy0) * W + int(s_idx[0] - self._ix0)
        # rays relative to the sensor's cell: start in [0, 1)^2, exact integer cell offsets
        # x - floor(x) rounds up to exactly 1.0 for tiny negative x; keep it below 1
        start_rel = np.minimum(s_cell - s_idx, np.nextafter(1.0, 0.0))
        end_rel = e_cell - s_idx
        miss = self._caster.cells(start_rel, end_rel, W)
        miss += sensor_flat
        e_off = (e_idx - s_idx).astype(np.intp)
        hit = e_off[:, 1] * W + e_off[:, 0] + sensor_flat

        # Gather every value before writing any: duplicated indices then all write the
        # same value (one update per cell), and writing hits last gives them precedence.
        L_hit = _known(flat_L[hit])
        if self._values.size < miss.size:
            self._values = np.empty(max(miss.size, 2 * self._values.size), dtype=np.float32)
        # mode="clip" only because take buffers out= in its default mode; the margin kept
        # by _reserve_cells puts every index in range
        L_miss = _known(np.take(flat_L, miss, out=self._values[: miss.size], mode="clip"))
        L_sensor = float(np.nan_to_num(flat_L[sensor_flat], nan=0.0))
        L_miss -= np.float32(self.log_odds_miss)
        np.maximum(L_miss, np.float32(self.log_odds_min), out=L_miss)
        flat_L[miss] = L_miss
        flat_L[sensor_flat] = max(L_sensor - self.log_odds_miss, self.log_odds_min)
        flat_L[hit] = np.minimum(L_hit + np.float32(self.log_odds_hit), self.log_odds_max)

    # ---------------------------------------------------------------- export

    def probabilities(self) -> Array:
        """(H, W) occupancy probability in [0, 1], row 0 = lowest y; NaN where unknown."""
        L = self._L.astype(np.float64)
        with np.errstate(over="ignore"):
            return 1.0 / (1.0 + np.exp(-L))

    def to_image(
        self, occupied_thresh: float = 0.65, free_thresh: float = 0.196
    ) -> NDArray[np.uint8]:
        """(H, W) trinary map_saver image, row 0 = TOP (max y).

        p >= occupied_thresh -> 0, p <= free_thresh -> 254, otherwise and unknown -> 205.
        """
        _check_thresholds(occupied_thresh, free_thresh)
        p = self.probabilities()
        image = np.full(p.shape, UNKNOWN_PIXEL, dtype=np.uint8)
        with np.errstate(invalid="ignore"):
            image[p >= occupied_thresh] = OCCUPIED_PIXEL
            image[p <= free_thresh] = FREE_PIXEL
        return np.ascontiguousarray(image[::-1])

    def to_pgm_yaml(
        self,
        pgm_path: str | Path,
        yaml_path: str | Path,
        occupied_thresh: float = 0.65,
        free_thresh: float = 0.196,
    ) -> None:
        """Write a ROS map_server pair: binary PGM (P5, trinary) and its YAML.

        The YAML records the thresholds given; map_server decodes the pixels back to
        the same three classes only if free_thresh <= 50/255 (~0.196, the unknown
        pixel 205) and free_thresh > 1/255 (the free pixel 254); otherwise a warning.
        """
        image = self._exportable_image(occupied_thresh, free_thresh)
        if not (1.0 / 255.0 < free_thresh <= 50.0 / 255.0):
            log.warning(
                "grid: free_thresh %.3f makes map_server read the unknown (205) or free "
                "(254) pixels as another class; 0.196 keeps them apart",
                free_thresh,
            )
        pgm_path, yaml_path = Path(pgm_path), Path(yaml_path)
        _write_pgm(pgm_path, image)
        image_name = _relative_image_path(pgm_path, yaml_path)
        yaml_path.write_text(self.yaml_text(image_name, occupied_thresh, free_thresh))

    def yaml_text(
        self, image: str, occupied_thresh: float = 0.65, free_thresh: float = 0.196
    ) -> str:
        """The map_server YAML of ``to_pgm_yaml`` for an image file named ``image``."""
        self._exportable_image(occupied_thresh, free_thresh)  # same checks as the image
        origin = self.origin_xy
        meta = {
            "image": image,
            "resolution": self.resolution_m,
            "origin": [float(origin[0]), float(origin[1]), 0.0],
            "negate": 0,
            "occupied_thresh": float(occupied_thresh),
            "free_thresh": float(free_thresh),
            "mode": "trinary",
        }
        return yaml.safe_dump(meta, sort_keys=False, default_flow_style=None)

    def pgm_bytes(self, occupied_thresh: float = 0.65, free_thresh: float = 0.196) -> bytes:
        """The binary PGM of ``to_pgm_yaml``, in memory."""
        return _pgm_bytes(self._exportable_image(occupied_thresh, free_thresh))

    def png_bytes(self, occupied_thresh: float = 0.65, free_thresh: float = 0.196) -> bytes:
        """The PNG of ``to_png``, in memory."""
        buffer = io.BytesIO()
        self.to_png(buffer, occupied_thresh, free_thresh)
        return buffer.getvalue()

    def to_png(
        self,
        path: str | Path | BinaryIO,
        occupied_thresh: float = 0.65,
        free_thresh: float = 0.196,
    ) -> None:
        """Write the trinary image (as in the PGM, row 0 = top) as an 8-bit greyscale PNG."""
        from PIL import Image

        target = path if hasattr(path, "write") else Path(path)  # type: ignore[arg-type]
        Image.fromarray(self._exportable_image(occupied_thresh, free_thresh), mode="L").save(
            target, format="PNG"
        )

    def _exportable_image(self, occupied_thresh: float, free_thresh: float) -> NDArray[np.uint8]:
        if self._L.size == 0:
            raise MapError("grid: nothing to export, no beam was integrated")
        return self.to_image(occupied_thresh, free_thresh)


# -------------------------------------------------------------------- ray traversal

# Samples per block of the traversal: a block's temporaries stay in the L2 cache, which
# made the traversal ~3x faster than whole-scan arrays on the development machine.
_BLOCK_SAMPLES = 32768
_BLOCK_ROWS = 32


class _RayCaster:
    """Vectorised supercover traversal of one scan's rays, with reusable buffers.

    A segment enters a new cell exactly where it crosses a grid line, so the cells it
    passes through are its start cell and, for every crossing of a vertical line x = c
    or a horizontal line y = c, the cell on the far side. Both families are generated
    for all rays at once; no ordering is needed because the grid updates each cell once
    per scan whatever the multiplicity. The last crossing enters the endpoint cell,
    which the grid then overrides with its hit.

    For the crossings of the lines major = c (major = x for vertical lines), in cell
    units relative to the start cell (start s in [0, 1)^2, so floor(s_major) = 0), the
    k-th crossing, k = 1..n with n = |floor(e_major)|, is at the line c_k = k if the ray
    goes up, 1 - k if down. There the ray enters major cell sgn k, at the minor
    coordinate s_minor + slope (c_k - s_major) = a + b k. Its flat offset is

        P floor(a + b k) + q k,   P = minor stride, q = sgn * major stride.

    Rays are sorted by n and evaluated in blocks of rows: k = 1..min(n) of a block as
    one rank-2 product [b a] [k; 1], the ragged rest with k clamped to each ray's n
    (the clamped padding repeats a ray's last cell, harmlessly).
    """

    def __init__(self) -> None:
        self._k1 = np.ones((2, 0))  # rows k = 1, 2, ... and 1
        self._out = np.empty(0, dtype=np.intp)
        self._u = np.empty(_BLOCK_SAMPLES)
        self._t = np.empty(_BLOCK_SAMPLES)

    def cells(self, start: Array, end: Array, stride: int) -> NDArray[np.intp]:
        """Flat offsets (row * stride + column) from the start cell of the cells entered
        by each segment start -> end[i], with repeats; a view of an internal buffer.

        start: (2,) in [0, 1)^2, end: (B, 2); cell units relative to the start cell.
        """
        n_xy = np.abs(np.floor(end))
        n_max = int(n_xy.max(initial=0.0))
        if self._k1.shape[1] < n_max:
            m = max(n_max, 2 * self._k1.shape[1])
            self._k1 = np.vstack((np.arange(1.0, m + 1.0), np.ones(m)))
        if self._u.size < n_max:  # a block holds at least one whole ray
            self._u, self._t = np.empty(n_max), np.empty(n_max)
        # upper bound of the samples, padding included: each block pads to at most
        # its longest ray
        bound = int(n_xy.sum()) + 2 * _BLOCK_ROWS * n_max
        if self._out.size < bound:
            self._out = np.empty(max(bound, 2 * self._out.size), dtype=np.intp)
        pos = self._crossings(start[0], start[1], end[:, 0], end[:, 1], float(stride), 1.0, 0)
        pos = self._crossings(start[1], start[0], end[:, 1], end[:, 0], 1.0, float(stride), pos)
        return self._out[:pos]

    def _crossings(
        self,
        s_major: float,
        s_minor: float,
        e_major: Array,
        e_minor: Array,
        P: float,
        Q: float,
        pos: int,
    ) -> int:
        """Write the cells entered at the crossings of the lines major = const at pos."""
        n = np.abs(np.floor(e_major))
        order = np.argsort(n, kind="stable")
        order = order[np.searchsorted(n[order], 0.5) :]  # rays with no crossing
        if order.size == 0:
            return pos
        n, e_major, e_minor = n[order], e_major[order], e_minor[order]
        d_major = e_major - s_major  # non-zero: every ray left crosses a line
        sgn = np.where(d_major > 0, 1.0, -1.0)
        slope = (e_minor - s_minor) / d_major
        # c_k - s_major = sgn k + (0 if up else 1) - s_major
        a = s_minor + slope * (np.where(sgn > 0, 0.0, 1.0) - s_major)
        b = slope * sgn
        q = sgn * Q
        ba = np.column_stack((b, a))
        k1 = self._k1
        rows = min(_BLOCK_ROWS, max(1, _BLOCK_SAMPLES // int(n[-1])))
        for i in range(0, n.size, rows):
            j = min(i + rows, n.size)
            g, lo, K = j - i, int(n[i]), int(n[j - 1])  # sorted: shortest, longest
            # k = 1..lo, common to all rows of the block
            out = self._out[pos : pos + g * lo].reshape(g, lo)
            u = self._u[: g * lo].reshape(g, lo)
            t = self._t[: g * lo].reshape(g, lo)
            np.matmul(ba[i:j], k1[:, :lo], out=u)
            np.floor(u, out=u)
            if P != 1.0:
                u *= P
            np.multiply(q[i:j, None], k1[0:1, :lo], out=t)
            u += t
            np.copyto(out, u, casting="unsafe")
            pos += g * lo
            if K == lo:
                continue
            # k = lo+1..K, clamped to each row's n
            w = K - lo
            out = self._out[pos : pos + g * w].reshape(g, w)
            u = self._u[: g * w].reshape(g, w)
            kk = self._t[: g * w].reshape(g, w)
            np.minimum(k1[0:1, lo:K], n[i:j, None], out=kk)
            np.multiply(kk, b[i:j, None], out=u)
            u += a[i:j, None]
            np.floor(u, out=u)
            if P != 1.0:
                u *= P
            kk *= q[i:j, None]
            u += kk
            np.copyto(out, u, casting="unsafe")
            pos += g * w
        return pos


# -------------------------------------------------------------------- map files


@dataclass(frozen=True, eq=False)
class MapImage:
    """A map_server image + YAML pair, as read back.

    image: (H, W) uint8 pixels as stored, row 0 = TOP (max y).
    resolution_m: cell side [m]. origin: (3,) world pose (x, y, yaw) [m, m, rad] of the
    lower-left pixel. occupied_thresh, free_thresh, negate, mode: as in the YAML.
    """

    image: NDArray[np.uint8]
    resolution_m: float
    origin: Array
    negate: int
    occupied_thresh: float
    free_thresh: float
    mode: str
    image_path: Path

    def occupancy(self) -> NDArray[np.int8]:
        """(H, W) map_server's reading, row 0 = top: 100 occupied, 0 free, -1 unknown.

        As map_server does: p = (255 - pixel) / 255 (pixel / 255 with negate),
        occupied if p > occupied_thresh, free if p < free_thresh.
        """
        pix = self.image.astype(np.float64)
        p = pix / 255.0 if self.negate else (255.0 - pix) / 255.0
        out = np.full(self.image.shape, -1, dtype=np.int8)
        out[p > self.occupied_thresh] = 100
        out[p < self.free_thresh] = 0
        return out


def read_map_yaml(yaml_path: str | Path) -> MapImage:
    """Load a map_server YAML and the PGM/PNG image it names (relative to the YAML)."""
    yaml_path = Path(yaml_path)
    try:
        meta = yaml.safe_load(yaml_path.read_text())
    except yaml.YAMLError as exc:
        raise ParseError(f"map YAML: {exc}", path=str(yaml_path)) from exc
    if not isinstance(meta, dict):
        raise ParseError("map YAML: expected a mapping", path=str(yaml_path))
    missing = [k for k in ("image", "resolution", "origin") if k not in meta]
    if missing:
        raise ParseError(f"map YAML: missing keys {missing}", path=str(yaml_path))
    image_path = Path(str(meta["image"]))
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    try:
        origin = np.asarray(meta["origin"], dtype=np.float64).reshape(3)
        resolution = float(meta["resolution"])
        negate = int(meta.get("negate", 0))
        occupied = float(meta.get("occupied_thresh", 0.65))
        free = float(meta.get("free_thresh", 0.196))
    except (TypeError, ValueError) as exc:
        raise ParseError(f"map YAML: {exc}", path=str(yaml_path)) from exc
    if image_path.suffix.lower() == ".pgm":
        image = _read_pgm(image_path)
    else:
        from PIL import Image

        with Image.open(image_path) as img:
            image = np.asarray(img.convert("L"), dtype=np.uint8)
    return MapImage(
        image,
        resolution,
        origin,
        negate,
        occupied,
        free,
        str(meta.get("mode", "trinary")),
        image_path,
    )


def _write_pgm(path: Path, image: NDArray[np.uint8]) -> None:
    path.write_bytes(_pgm_bytes(image))


def _pgm_bytes(image: NDArray[np.uint8]) -> bytes:
    H, W = image.shape
    header = f"P5\n# slamd occupancy grid\n{W} {H}\n255\n".encode("ascii")
    return header + np.ascontiguousarray(image, dtype=np.uint8).tobytes()


def _read_pgm(path: Path) -> NDArray[np.uint8]:
    """An 8-bit binary (P5) PGM, comments allowed in the header."""
    data = path.read_bytes()
    fields: list[bytes] = []
    pos = 0
    while len(fields) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.find(b"\n", pos)
            if pos < 0:
                break
            continue
        end = pos
        while end < len(data) and not data[end : end + 1].isspace():
            end += 1
        if end == pos:
            break
        fields.append(data[pos:end])
        pos = end
    if len(fields) < 4 or fields[0] != b"P5":
        raise ParseError("PGM: expected a binary (P5) header 'P5 W H maxval'", path=str(path))
    try:
        W, H, maxval = int(fields[1]), int(fields[2]), int(fields[3])
    except ValueError as exc:
        raise ParseError(f"PGM: bad header {fields}", path=str(path)) from exc
    if maxval != 255:
        raise ParseError(f"PGM: only 8-bit images (maxval 255), got {maxval}", path=str(path))
    pos += 1  # the single whitespace after maxval
    if H <= 0 or W <= 0 or len(data) - pos < H * W:
        raise ParseError(f"PGM: expected {H} x {W} pixels after the header", path=str(path))
    pixels = np.frombuffer(data, dtype=np.uint8, count=H * W, offset=pos)
    return pixels.reshape(H, W).copy()


def _relative_image_path(image_path: Path, yaml_path: Path) -> str:
    return os.path.relpath(image_path.resolve(), yaml_path.resolve().parent)


def _known(values: NDArray[np.float32]) -> NDArray[np.float32]:
    """values with unknown (NaN) set to log-odds 0, in place."""
    np.copyto(values, np.float32(0.0), where=np.isnan(values))
    return values


def _check_thresholds(occupied_thresh: float, free_thresh: float) -> None:
    if not (0.0 < free_thresh < occupied_thresh < 1.0):
        raise ConfigError(
            f"grid: need 0 < free_thresh ({free_thresh}) < occupied_thresh ({occupied_thresh}) < 1"
        )


def _as_pose(T: ArrayLike) -> Array:
    p = np.asarray(T, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ScanError(f"T_world_laser: expected a finite (x, y, theta), got {T!r}")
    return p
