"""Match covariance: the inverse Hessian of the matching cost, in GTSAM tangent order.

seed 003, section IV. The matchers minimise F = 1/2 sum_i e_i^T P_ei^-1 e_i (eq. 7) over
the plain pose parameters q = (x, y, theta) of the new scan in the reference frame. The
Gauss-Newton normal equations (eqs. 8-9) are

    H = sum_i Jq_i^T P_ei^-1 Jq_i,   g = sum_i Jq_i^T P_ei^-1 e_i,   dq = H^-1 g,

and the covariance of the estimator is their inverse, P_qmin = [Jq^T P_e^-1 Jq]^-1
(eq. 10), which we scale by the residual variance s^2 = chi2 / (m - 3) (m scalar
residuals) so that a mis-sized point noise model does not make it over- or
under-confident.

Jq is the Jacobian of q (+) n_i w.r.t. q: [[1, 0, u_i], [0, 1, v_i]] with
(u_i, v_i) = d(R(theta) n_i)/dtheta = (-(R n_i)_y, (R n_i)_x). Every matcher builds its
normal equations with one of the two helpers here (2-D residuals with a 2x2 weight, or
scalar residuals along a normal), so eq. (10) is written once.

Frames: gtsam's BetweenFactorPose2 wants the covariance of xi in T_true = T_est * Exp(xi).
To first order d(params) = A xi with A = blockdiag(R(theta), 1), hence
cov_xi = A^-1 cov_params A^-T.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam.geometry import Array

FloatArray = NDArray[np.float64]


def _block_rotation(theta: float) -> Array:
    """A = blockdiag(R(theta), 1): d(params) = A xi for T = T_est * Exp(xi)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def params_to_tangent(cov_params: ArrayLike, theta: float) -> Array:
    """Covariance of (x, y, theta) parameters -> covariance of GTSAM's Pose2 local xi.

    cov_params: (3, 3) of the plain parameters in the reference frame; theta [rad] is
    the estimate's heading. Returns A^-1 cov A^-T, A = blockdiag(R(theta), 1).
    """
    A_inv = _block_rotation(-theta)
    cov = A_inv @ np.asarray(cov_params, dtype=np.float64) @ A_inv.T
    return 0.5 * (cov + cov.T)


def tangent_to_params(cov_tangent: ArrayLike, theta: float) -> Array:
    """Inverse of params_to_tangent: A cov_xi A^T."""
    A = _block_rotation(theta)
    cov = A @ np.asarray(cov_tangent, dtype=np.float64) @ A.T
    return 0.5 * (cov + cov.T)


def normal_equations_point(
    u: FloatArray,
    v: FloatArray,
    w_xx: FloatArray | float,
    w_xy: FloatArray | float,
    w_yy: FloatArray | float,
    e_x: FloatArray,
    e_y: FloatArray,
) -> tuple[Array, Array, float]:
    """H, g and chi2 = sum e^T W e for 2-D residuals e_i = a_i - q (+) n_i.

    u, v: (N,) the theta column of Jq_i [m]; w_*: (N,) or scalar, the entries of the
    weight W_i = P_ei^-1 [1/m^2] (1, 0, 1 for the isotropic point-to-point ICP);
    e_x, e_y: (N,) residuals [m]. Returns H (3, 3), g (3,), chi2.
    """
    we_x = w_xx * e_x + w_xy * e_y  # W e
    we_y = w_xy * e_x + w_yy * e_y
    wu = w_xx * u + w_xy * v  # W (u, v)
    wv = w_xy * u + w_yy * v
    n = e_x.shape[0]
    s_xx = float(np.sum(w_xx)) if np.ndim(w_xx) else float(w_xx) * n
    s_xy = float(np.sum(w_xy)) if np.ndim(w_xy) else float(w_xy) * n
    s_yy = float(np.sum(w_yy)) if np.ndim(w_yy) else float(w_yy) * n
    s_u, s_v = float(np.sum(wu)), float(np.sum(wv))
    H = np.array([[s_xx, s_xy, s_u], [s_xy, s_yy, s_v], [s_u, s_v, float(u @ wu + v @ wv)]])
    g = np.array([float(np.sum(we_x)), float(np.sum(we_y)), float(u @ we_x + v @ we_y)])
    return H, g, float(e_x @ we_x + e_y @ we_y)


def normal_equations_line(
    n_x: FloatArray,
    n_y: FloatArray,
    u: FloatArray,
    v: FloatArray,
    w: FloatArray,
    e: FloatArray,
) -> tuple[Array, Array, float]:
    """H, g and chi2 for scalar residuals e_i = n_j^T (a_j - q (+) n_i) along normals.

    n_x, n_y: (N,) unit normals; u, v: (N,) theta column of Jq_i [m]; w: (N,) weights
    1/sigma_i^2 [1/m^2]; e: (N,) signed residuals [m]. The scalar Jacobian row is
    n^T Jq_i = (n_x, n_y, n_x u + n_y v).
    """
    j_t = n_x * u + n_y * v
    rows = np.stack((n_x, n_y, j_t))  # (3, N)
    H = (rows * w) @ rows.T
    we = w * e
    g = rows @ we
    return H, g, float(e @ we)


def solve_step(H: Array, g: Array) -> Array:
    """dq = H^-1 g, or the least-squares step where H is singular (a degenerate scene)."""
    try:
        return np.linalg.solve(H, g)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(H, g, rcond=None)[0]


def residual_variance(chi2: float, m: int, s2_min: float = 0.0) -> float:
    """s^2 = chi2 / (m - 3), the variance of unit weight of m scalar residuals, >= s2_min.

    s2_min = 1 where the weights are a noise model (pIC, point-to-line): the model is
    then a floor. Residual scatter below it does not mean a better sensor: the gate
    truncates the residuals (by 0.84 in variance at alpha = 0.95), association picks
    the nearest partner, and neighbouring pairs share reference points; in Monte-Carlo
    runs all three make s^2 ~ 0.7 while the estimate's true spread matches s^2 = 1.
    s^2 > 1 (unmodelled errors, a too optimistic noise model) still inflates.
    """
    return max(chi2 / max(m - 3, 1), s2_min)


def hessian_covariance_params(H: Array, chi2: float, m: int, s2_min: float = 0.0) -> Array:
    """seed 003 eq. (10), scaled: P_qmin = s^2 [Jq^T P_e^-1 Jq]^-1 in (x, y, theta) params."""
    try:
        H_inv = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        H_inv = np.linalg.pinv(H)
    cov = residual_variance(chi2, m, s2_min) * H_inv
    return 0.5 * (cov + cov.T)


def hessian_covariance(
    H: Array, chi2: float, m: int, theta: float, s2_min: float = 0.0
) -> Array:
    """Match covariance for gtsam: eq. (10) scaled by s^2, in Pose2 tangent order (x, y, theta).

    H: (3, 3) Gauss-Newton Hessian of the cost in the plain parameters at the estimate;
    chi2: sum of squared weighted residuals; m: number of scalar residuals; theta [rad]:
    heading of the estimate T_ref_new; s2_min: see residual_variance.
    """
    return params_to_tangent(hessian_covariance_params(H, chi2, m, s2_min), theta)
