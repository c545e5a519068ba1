"""MbICP: ICP in the metric of the sensor's configuration space (seed 000, section II).

The norm of a displacement q = (x, y, theta) is (seed 000, eq. 6)

    ||q|| = sqrt(x^2 + y^2 + L^2 theta^2),   L [m] a length (3 m in the papers),

and the distance between two points is the norm of the smallest q moving one onto the
other. Linearised in theta around the reference point r (the MbICP approximation, as in
the authors' implementation), for delta = c - r:

    d_ap(r, c)^2 = |delta|^2 - (delta_x r_y - delta_y r_x)^2 / (|r|^2 + L^2)
                 = delta^T M(r) delta,   M(r) = I - m m^T / (|r|^2 + L^2), m = (r_y, -r_x),

i.e. a residual along the arc of a rotation about the sensor (m) counts L^2 / (|r|^2 +
L^2) of a radial one: far points may move a lot under a small rotation.

Each iteration k (seed 000, section I, steps 1-2):

1. c_i = q_k (+) n_i; each c_i's closest reference point r_j under d_ap (eq. 1),
   among its `candidates` Euclidean nearest (a neighbour grid query; d_ap <= |delta|,
   so the search reaches max_correspondence_m * sqrt(1 + rho_max^2 / L^2); the
   candidates are re-ranked, not searched again, until some c_i moved requery_m);
   pairs with d_ap > max_correspondence_m are dropped (the authors' Br).
2. Outliers: the trim_fraction of pairs with the largest d_ap are dropped (the
   authors' trimmed `filter`); the IDA matcher (slam.matching.ida) replaces this step.
3. q_min = argmin sum_i d_ap(r_j, q (+) c_i)^2 with q (+) c ~ c + (x - theta c_y,
   y + theta c_x): one weighted linear least squares (eq. 2, `metric_step`), and
   q_{k+1} = q_min (+) q_k. Stop when the step is below epsilon (associate.Settling).

As in seed 000's experiments this is the standard MbICP: the refinements of the MbICP
paper (projection filter, interpolation between reference points) are left out. The
candidates come from a neighbour search instead of the authors' window of bearings (Bw), so
the reference may be any point set (a local map too); convergence is associate.Settling
instead of the authors' two consecutive small steps; P_init is not used.

Covariance: seed 003 eq. (10) applied to this cost, s^2 (Jq^T M Jq)^-1 with the metric
weights M(r_j) and s^2 = chi2 / (2N - 3) its residual variance (covariance.
hessian_covariance), then rotated into GTSAM's Pose2 tangent. The point covariances
are not used: MbICP's cost is the metric, not a Mahalanobis distance (with them it would
be pIC), and the Hessian of one cost with another cost's weights describes neither.
Like point-to-point ICP it is optimistic (pairing the samples of two scans counts the
offset along a wall as information); tests/test_matching_mbicp.py states the factor.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from slam.covariance import (
    add_point_pair,
    hessian_covariance,
    normal_equations_point,
    solve_step,
    symmetrise_upper,
)
from slam.geometry import Array, compose, wrap_angle
from slam.matching.associate import Settling, compound, reference_model, validate_pose_inputs
from slam.matching.base import MatchResult, failed_result
from slam.matching.kernels import GridArrays, knn
from slam.scan import Points2D

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


def metric_weights(r: FloatArray, L_m: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """M(r) = I - m m^T / (|r|^2 + L^2), m = (r_y, -r_x), as (xx, xy, yy); r: (N, 2) [m]."""
    K = r[:, 0] ** 2 + r[:, 1] ** 2 + L_m * L_m
    return 1.0 - r[:, 1] ** 2 / K, r[:, 0] * r[:, 1] / K, 1.0 - r[:, 0] ** 2 / K


@njit(cache=True, error_model="numpy")
def metric_distance_sq_point(r_x: float, r_y: float, c_x: float, c_y: float, L_m: float) -> float:
    """d_ap(r, c)^2 [m^2] of one pair (MbICP's linearisation of seed 000 eq. 6)."""
    d_x, d_y = c_x - r_x, c_y - r_y
    cross = d_x * r_y - d_y * r_x
    K = r_x * r_x + r_y * r_y + L_m * L_m
    return d_x * d_x + d_y * d_y - cross * cross / K


@njit(cache=True, error_model="numpy")
def _metric_distance_sq(r: FloatArray, c: FloatArray, L_m: float) -> FloatArray:
    out = np.empty(r.shape[0])
    for i in range(r.shape[0]):
        out[i] = metric_distance_sq_point(r[i, 0], r[i, 1], c[i, 0], c[i, 1], L_m)
    return out


def metric_distance_sq(r: ArrayLike, c: ArrayLike, L_m: float) -> FloatArray:
    """d_ap(r, c)^2 [m^2] (metric_distance_sq_point); r, c: (..., 2), broadcast."""
    r_b, c_b = np.broadcast_arrays(np.asarray(r, np.float64), np.asarray(c, np.float64))
    d2 = _metric_distance_sq(r_b.reshape(-1, 2), c_b.reshape(-1, 2), L_m)
    return d2.reshape(r_b.shape[:-1])


@njit(cache=True, error_model="numpy")
def metric_normal_equations(r: FloatArray, c: FloatArray, L_m: float) -> tuple[Array, Array]:
    """H (3, 3) and g (3,) of seed 000 eq. (2) in the metric, for paired points r_i, c_i.

    r, c: (N, 2) in the reference frame [m]. q (+) c is linearised about the reference
    origin, c + J_i q with J_i = [[1, 0, -c_y], [0, 1, c_x]], so the cost
    sum (e_i - J_i q)^T M(r_i) (e_i - J_i q), e_i = r_i - c_i, is quadratic in q. With
    M = I - m m^T / K its normal equations are those of plain least squares less a
    rank-one term per pair: H = sum J^T J - s s^T / K, g = sum J^T e - s (m^T e) / K,
    s = J^T m. Both are sums over the pairs (IDA subtracts the pairs it drops).
    """
    H, SS, g, St = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3), np.zeros(3)
    S = np.empty(3)
    for i in range(r.shape[0]):
        u, v = -c[i, 1], c[i, 0]
        e_x, e_y = r[i, 0] - c[i, 0], r[i, 1] - c[i, 1]
        m_x, m_y = r[i, 1], -r[i, 0]
        k = 1.0 / np.sqrt(m_x * m_x + m_y * m_y + L_m * L_m)
        S[0], S[1], S[2] = m_x * k, m_y * k, (u * m_x + v * m_y) * k  # s / sqrt(K)
        t = (m_x * e_x + m_y * e_y) * k
        add_point_pair(H, g, u, v, 1.0, 0.0, 1.0, e_x, e_y)  # J^T J and J^T e
        for a in range(3):
            St[a] += S[a] * t
            for b in range(a, 3):
                SS[a, b] += S[a] * S[b]
    return symmetrise_upper(H) - symmetrise_upper(SS), g - St


def metric_step(r: FloatArray, c: FloatArray, L_m: float) -> Array:
    """q_min = argmin_q sum d_ap(r_i, q (+) c_i)^2 (eq. 2); r, c: (N, 2) [m]. Returns (3,)."""
    return solve_step(*metric_normal_equations(r, c, L_m))


class MbICPMatcher:
    """Metric-based ICP (see the module doc).

    L_m [m]: the length of the metric (eq. 6). max_correspondence_m [m]: the largest
    d_ap of a pair. candidates: Euclidean nearest reference points ranked by d_ap per
    new point. trim_fraction: share of the pairs with the largest d_ap dropped per
    iteration (0 keeps all). requery_m [m]: the neighbours are queried again once some
    c_i moved this far since the last query; until then its candidates are re-ranked.
    settle_iterations: consecutive steps below epsilon that end the match (Settling).
    """

    name = "mbicp"

    def __init__(
        self,
        *,
        L_m: float = 3.0,
        max_iterations: int = 40,
        epsilon_xy_m: float = 1e-4,
        epsilon_theta_rad: float = 1e-4,
        max_correspondence_m: float = 0.5,
        min_inliers: int = 30,
        candidates: int = 4,
        trim_fraction: float = 0.05,
        requery_m: float = 0.05,
        settle_iterations: int = 1,
    ) -> None:
        self.L_m = L_m
        self.max_iterations = max_iterations
        self.epsilon_xy_m = epsilon_xy_m
        self.epsilon_theta_rad = epsilon_theta_rad
        self.max_correspondence_m = max_correspondence_m
        self.min_inliers = max(min_inliers, 3)
        self.candidates = candidates
        self.trim_fraction = trim_fraction
        self.requery_m = requery_m
        self.settle_iterations = settle_iterations

    def match(
        self, reference: Points2D, new: Points2D, T_init: ArrayLike, P_init: ArrayLike
    ) -> MatchResult:
        """Align ``new`` to ``reference`` from T_init (x, y, theta); P_init is not used.

        Returns converged=False with T_init and P_init when fewer than min_inliers
        pairs remain; converged=False with the last estimate after max_iterations.
        """
        T_init, P_init = validate_pose_inputs(T_init, P_init)
        if len(reference) < 3 or len(new) < 3:
            return failed_result(self.name, T_init, P_init, 0, 0)
        r, n = reference.xy, new.xy
        ref = reference_model(reference)
        rho_max = float(np.sqrt(np.max(np.sum(r * r, axis=1))))
        reach_m = self.max_correspondence_m * np.sqrt(1.0 + rho_max**2 / self.L_m**2)
        K = min(self.candidates, len(reference))
        q = T_init.copy()
        q[2] = wrap_angle(q[2])
        grid = ref.grid.arrays  # type: ignore[union-attr]
        # the last query: where the c_i were, their candidates and which are missing
        c_query = np.full_like(n, np.inf)
        idx, miss = np.empty((0, K), np.intp), np.empty((0, K), np.bool_)
        converged = False
        settle = Settling.of(self)
        for k in range(1, self.max_iterations + 1):
            c, c_query, idx, miss, i, a, d2 = _metric_iteration(
                grid,
                ref.xy_pad,
                n,
                q,
                c_query,
                idx,
                miss,
                reach_m,
                self.requery_m**2,
                self.L_m,
                self.max_correspondence_m,
            )
            i, a, q_min = self._select(a, n[i], c[i], i, d2, q)
            if i.size < self.min_inliers:
                return failed_result(self.name, T_init, P_init, k, int(i.size))
            q_prev, q = q, compose(q_min, q)  # q_{k+1} = q_min (+) q_k
            final = settle(q_prev, q)
            if final is not None:
                q, converged = final, True
                break
        return self._result(a, n[i], q, converged, k)

    def _select(
        self, a: FloatArray, n: FloatArray, c: FloatArray, i: IntArray, d2: FloatArray, q: Array
    ) -> tuple[IntArray, FloatArray, Array]:
        """Drop the trim_fraction worst pairs, solve eq. (2) on the rest: (i, a_i, q_min).

        a, n, c: (N, 2) partners, new points and c_i = q (+) n_i of the pairs i (N,).
        """
        drop = int(self.trim_fraction * i.size)
        if drop:
            keep = np.argpartition(d2, i.size - drop - 1)[: i.size - drop]
            i, a, c = i[keep], a[keep], c[keep]
        if i.size < self.min_inliers:
            return i, a, np.zeros(3)
        return i, a, metric_step(a, c, self.L_m)

    def _result(
        self, r: FloatArray, n: FloatArray, q: Array, converged: bool, iterations: int
    ) -> MatchResult:
        """Eq. (10) of the metric cost at q for the final pairs (r_j, n_i), and the RMS."""
        c, u, v = compound(q, n)
        e = r - c
        H, _, chi2 = normal_equations_point(u, v, *metric_weights(r, self.L_m), e[:, 0], e[:, 1])
        return MatchResult(
            T_ref_new=q,
            covariance=hessian_covariance(H, chi2, 2 * n.shape[0], float(q[2])),
            converged=converged,
            iterations=iterations,
            inliers=int(n.shape[0]),
            error=float(np.sqrt(np.mean(np.sum(e * e, axis=1)))),
            method=self.name,
        )


@njit(cache=True, error_model="numpy")
def _metric_iteration(
    grid: GridArrays,
    r_pad: FloatArray,
    n: FloatArray,
    q: Array,
    c_query: FloatArray,
    idx: IntArray,
    miss: NDArray[np.bool_],
    reach_m: float,
    requery_m2: float,
    L_m: float,
    max_correspondence_m: float,
) -> tuple[FloatArray, FloatArray, IntArray, NDArray[np.bool_], IntArray, FloatArray, FloatArray]:
    """Step 1 at q: c_i = q (+) n_i; its candidates (the last query's, or queried again
    within reach_m if some c_i moved more than sqrt(requery_m2) from c_query); their
    d_ap-closest. Returns c, the query's (c_query, idx, miss) and _metric_associate's.

    r_pad: (M + 1, 2) reference points and the padding row of a miss; idx, miss: (N, K).
    """
    c, _, _ = compound(q, n)
    moved2 = 0.0  # max |c_i - c_query_i|^2, NaN if any is (then no query, as np.max)
    for k in range(c.shape[0]):
        d_x, d_y = c[k, 0] - c_query[k, 0], c[k, 1] - c_query[k, 1]
        e2 = d_x * d_x + d_y * d_y
        if e2 > moved2 or np.isnan(e2):
            moved2 = e2
        if np.isnan(moved2):
            break
    if moved2 > requery_m2 or idx.shape[0] == 0:
        dist, idx = knn(grid, c, idx.shape[1], reach_m)
        miss, c_query = np.isinf(dist), c
    i, a, d2 = _metric_associate(r_pad, idx, miss, c, L_m, max_correspondence_m)
    return c, c_query, idx, miss, i, a, d2


@njit(cache=True, error_model="numpy")
def _metric_associate(
    r_pad: FloatArray,
    idx: IntArray,
    miss: NDArray[np.bool_],
    c: FloatArray,
    L_m: float,
    max_correspondence_m: float,
) -> tuple[IntArray, FloatArray, FloatArray]:
    """(i, a_i, d_ap^2): each c_i's d_ap-closest candidate a_i (eq. 1) within the bound."""
    i, a, d2 = np.empty(c.shape[0], np.intp), np.empty((c.shape[0], 2)), np.empty(c.shape[0])
    pairs = 0
    for ic in range(c.shape[0]):
        b, D2_b = -1, np.inf
        for k in range(idx.shape[1]):
            if not miss[ic, k]:
                r = r_pad[idx[ic, k]]
                D2 = metric_distance_sq_point(r[0], r[1], c[ic, 0], c[ic, 1], L_m)
                if D2 < D2_b:
                    b, D2_b = k, D2
        if b >= 0 and D2_b <= max_correspondence_m**2:
            i[pairs], d2[pairs] = ic, D2_b
            a[pairs] = r_pad[idx[ic, b]]
            pairs += 1
    return i[:pairs], a[:pairs], d2[:pairs]
