"""The Cramér-Rao lower bound for ``T_planned_actual``, efficiency and covariance consistency.

Measurement model
-----------------
Grid point ``i`` stands at an unknown true position ``x_i`` (planned frame,
mm). From the planned base it is seen at ``x_i``, from the actual base at
``T^-1 x_i`` with ``T = T_planned_actual``. Both point sets are noisy, and the
``x_i`` are nuisance parameters: nobody knows where the robot really put the
target.

* **Camera.** A blob's centroid ``(u, v)`` (px) and area ``A`` (px²) are the
  exact silhouette (:mod:`cameras.silhouette`) of the target at ``x_i``, plus
  independent Gaussian noise of one-sigma ``pixel_std`` on ``u`` and ``v`` and
  ``area_std`` on ``A`` (the depth-from-area noise). The Fisher information
  of the camera-frame centre ``c`` is ``H^T diag(s_u², s_v², s_A²)^-1 H`` with
  ``H = d(u, v, A) / d c``; when the area's one-sigma is a fixed fraction of
  the area (``area_std = rel * A(c)``) the variance depends on ``c`` too and
  adds ``2 grad(A) grad(A)^T / A²`` (the Gaussian Fisher information of a
  parameter-dependent variance).
* **Encoders.** Joint readings ``q + N(0, diag(joint_std²))``; the target
  centre is the tool origin, ``p = fk(q)``. The tool's orientation is not used
  by the point estimators, so it is a nuisance too; eliminating it leaves the
  position information ``(J_p Sigma_q J_p^T)^-1`` with ``J_p = d p / d q``
  (the marginal of the 6-D pose covariance ``J Sigma_q J^T``).

With per-point information ``I_p`` (planned) and ``I_a`` (actual) on the
point positions, eliminating the nuisance ``x_i`` (a Schur complement of the
full Fisher matrix; by Woodbury) leaves the Fisher information of the left
perturbation ``xi`` of ``docs/conventions.md`` (``T_true = exp_se3(xi) @ T``)::

    F = sum_i J_i^T S_i^-1 J_i,   S_i = I_p,i^-1 + R I_a,i^-1 R^T,
    J_i = d (exp_se3(xi) T p_actual,i) / d xi = [I, -skew(x_i)]

and the bound ``cov(xi_hat) >= F^-1``. It is exactly the covariance the
weighted estimator reports, evaluated at the truth. When both sensors see a
point, their informations on that point add (same ``x_i``, independent noise)
before the elimination: that is the *fused* bound.

Efficiency and consistency
--------------------------
Errors are reported as the translation error ``t_hat - t_true`` (mm) and the
rotation error ``omega = log(R_true R_hat^T)`` (rad, planned frame); their
bounds follow from ``F^-1`` by ``d t / d xi = [I, -skew(t)]``. The efficiency
of an estimator is ``CRLB / MSE`` (trace over the translation, trace over the
rotation, and per axis); 1 is the best any unbiased estimator can do. The
normalised estimation error squared ``NEES = xi^T P^-1 xi`` with the
covariance ``P`` an estimator reports is chi-square with 6 degrees of freedom
when ``P`` is honest; the average over ``n`` trials is then within
``chi2.ppf([0.025, 0.975], 6 n) / n`` with probability 95 %.

Everything here is a pure function of arrays (mm, rad, px).
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from cameras.silhouette import SHAPES, disc_ellipse, sphere_ellipse, sphere_ellipse_jacobian
from cameras.transforms import log_so3, skew
from pipeline.robot.encoders import encoder_points

__all__ = [
    "POSE_DOF",
    "camera_measurement_jacobian",
    "camera_point_information",
    "encoder_point_covariance",
    "encoder_point_information",
    "pose_information",
    "crlb_from_information",
    "pose_crlb",
    "fused_point_information",
    "error_bounds",
    "pose_errors",
    "efficiency",
    "nees",
    "nees_band",
    "nees_consistency",
]

#: Degrees of freedom of ``T_planned_actual``.
POSE_DOF = 6


def _sym(C: np.ndarray) -> np.ndarray:
    return 0.5 * (C + np.swapaxes(C, -1, -2))


def camera_measurement_jacobian(K: np.ndarray, c_camera: np.ndarray, radius: float, shape: str = "sphere") -> np.ndarray:
    """Jacobian of a blob's ``(u, v, area)`` with respect to the target centre.

    Parameters
    ----------
    K : (3, 3) float, px
    c_camera : (N, 3) float, mm, camera frame
        True target centres.
    radius : float, mm
    shape : {"sphere", "disc"}
        A disc faces the camera (its image is the axis-aligned ellipse of
        area ``pi fx fy R² / Z²`` centred on the projection of its centre).

    Returns
    -------
    H : (N, 3, 3) float
        Rows ``(u, v, area)`` (px, px, px²), columns ``(X, Y, Z)`` (mm).
    """
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    c = np.atleast_2d(np.asarray(c_camera, dtype=float))
    if shape == "sphere":
        return sphere_ellipse_jacobian(K, c, radius)
    K = np.asarray(K, dtype=float)
    X, Y, Z = c.T
    fx, fy = K[0, 0], K[1, 1]
    H = np.zeros((len(c), 3, 3))
    # [u, v] = K[:2, :2] @ [X / Z, Y / Z] + K[:2, 2]
    dm = np.zeros((len(c), 2, 3))
    dm[:, 0, 0] = 1.0 / Z
    dm[:, 1, 1] = 1.0 / Z
    dm[:, 0, 2] = -X / Z**2
    dm[:, 1, 2] = -Y / Z**2
    H[:, :2] = K[:2, :2] @ dm
    H[:, 2, 2] = -2.0 * np.pi * fx * fy * radius**2 / Z**3
    return H


def camera_point_information(
    K: np.ndarray,
    T_base_camera: np.ndarray,
    c_camera: np.ndarray,
    radius: float,
    shape: str,
    pixel_std: float | np.ndarray,
    *,
    area_std_rel: float | None = None,
    area_std_px2: float | np.ndarray | None = None,
) -> np.ndarray:
    """Fisher information on each target centre from one blob measurement.

    Parameters
    ----------
    K : (3, 3) float, px
    T_base_camera : (4, 4) float
        The camera's pose in the base frame it is fixed to.
    c_camera : (N, 3) float, mm, camera frame
        True target centres.
    radius : float, mm
    shape : {"sphere", "disc"}
    pixel_std : float or (N,) float, px
        One-sigma of ``u`` and of ``v``.
    area_std_rel : float, optional
        One-sigma of the area as a fraction of the true area (the variance
        then depends on the point: its information is included).
    area_std_px2 : float or (N,) float, px², optional
        One-sigma of the area in px², fixed. Exactly one of ``area_std_rel`` and
        ``area_std_px2`` must be given.

    Returns
    -------
    info_base : (N, 3, 3) float, mm^-2, base frame
        The inverse is the covariance of an efficient point estimate; it
        equals :func:`pipeline.vision.points.camera_points`' covariance at the
        noiseless blob.
    """
    if (area_std_rel is None) == (area_std_px2 is None):
        raise ValueError("give exactly one of area_std_rel and area_std_px2")
    c = np.atleast_2d(np.asarray(c_camera, dtype=float))
    n = len(c)
    H = camera_measurement_jacobian(K, c, radius, shape)
    s_uv = np.broadcast_to(np.asarray(pixel_std, dtype=float), (n,))
    if np.any(s_uv <= 0):
        raise ValueError("pixel_std must be > 0 px")
    if area_std_rel is not None:
        if not area_std_rel > 0:
            raise ValueError(f"area_std_rel must be > 0, got {area_std_rel}")
        A = (sphere_ellipse(K, c, radius) if shape == "sphere" else disc_ellipse(K, c, radius)).area
        s_A = area_std_rel * A
    else:
        s_A = np.broadcast_to(np.asarray(area_std_px2, dtype=float), (n,))
        A = None
    if np.any(s_A <= 0):
        raise ValueError("the area's one-sigma must be > 0 px²")
    w = np.stack([1.0 / s_uv**2, 1.0 / s_uv**2, 1.0 / s_A**2], axis=1)  # (N, 3)
    info = np.einsum("nki,nk,nkj->nij", H, w, H)
    if A is not None:
        gA = H[:, 2, :]  # d area / d c
        info = info + 2.0 * gA[:, :, None] * gA[:, None, :] / (A**2)[:, None, None]
    R = np.asarray(T_base_camera, dtype=float)[:3, :3]
    return _sym(R @ info @ R.T)


def encoder_point_covariance(robot, Q: np.ndarray, joint_std: float | np.ndarray) -> np.ndarray:
    """Covariance ``J_p Sigma_q J_p^T`` of the tool origin from noisy joint readings.

    That of :func:`pipeline.robot.encoders.encoder_points` (what ``basecal run`` assumes).

    Parameters
    ----------
    robot : pipeline.robot.kinematics.SerialRobot
        A DH or URDF robot.
    Q : (N, n) float, rad
        True joint angles.
    joint_std : float or (n,) float, rad

    Returns
    -------
    cov_base : (N, 3, 3) float, mm², base frame
    """
    return _sym(encoder_points(robot, Q, joint_std)[1])


def encoder_point_information(robot, Q: np.ndarray, joint_std: float | np.ndarray) -> np.ndarray:
    """Fisher information on the tool origin from one set of joint readings.

    The tool orientation is a nuisance (the point estimators do not use it),
    so this is the inverse of the marginal position covariance
    :func:`encoder_point_covariance`.

    Returns
    -------
    info_base : (N, 3, 3) float, mm^-2, base frame
    """
    return _sym(np.linalg.inv(encoder_point_covariance(robot, Q, joint_std)))


def fused_point_information(*infos: np.ndarray | None) -> np.ndarray:
    """Information on the same points from independent sensors: the sum.

    Parameters
    ----------
    *infos : (N, 3, 3) float or None
        ``None`` entries are skipped.

    Returns
    -------
    (N, 3, 3) float
    """
    present = [np.asarray(i, dtype=float) for i in infos if i is not None]
    if not present:
        raise ValueError("no information to fuse")
    return _sym(sum(present))


def pose_information(
    x_planned: np.ndarray, T_planned_actual: np.ndarray, info_planned: np.ndarray, info_actual: np.ndarray
) -> np.ndarray:
    """Fisher information of ``T_planned_actual`` with the true points eliminated.

    Parameters
    ----------
    x_planned : (N, 3) float, mm, planned frame
        True grid points.
    T_planned_actual : (4, 4) float
        True displacement.
    info_planned : (N, 3, 3) float, mm^-2, planned frame
        Information on each point measured from the planned base.
    info_actual : (N, 3, 3) float, mm^-2, actual frame
        Information on each point measured from the actual base.

    Returns
    -------
    F : (6, 6) float
        Information of the left perturbation ``xi = [rho, omega]`` (mm, rad):
        ``sum_i J_i^T S_i^-1 J_i`` with ``S_i = inv(info_planned_i) + R inv(info_actual_i) R^T``
        and ``J_i = [I, -skew(x_i)]``.
    """
    x = np.atleast_2d(np.asarray(x_planned, dtype=float))
    n = len(x)
    R = np.asarray(T_planned_actual, dtype=float)[:3, :3]
    Cp = np.linalg.inv(np.asarray(info_planned, dtype=float))
    Ca = np.linalg.inv(np.asarray(info_actual, dtype=float))
    S = Cp + R @ Ca @ R.T
    W = np.linalg.inv(_sym(S))
    J = np.zeros((n, 3, 6))
    J[:, :, :3] = np.eye(3)
    J[:, :, 3:] = -skew(x)
    F = np.einsum("nki,nkl,nlj->ij", J, W, J)
    return _sym(F)


def crlb_from_information(F: np.ndarray, rcond: float = 1e-12) -> np.ndarray:
    """The bound ``F^-1``; raises ``ValueError`` when ``F`` is singular (the pose is not determined)."""
    F = _sym(np.asarray(F, dtype=float))
    w = np.linalg.eigvalsh(F)
    if not np.all(np.isfinite(w)) or w[0] <= rcond * w[-1]:
        raise ValueError(
            f"the Fisher information is singular (eigenvalues {w[0]:.3g} .. {w[-1]:.3g}): "
            "the displacement is not determined by these points (need >= 3 non-collinear ones)"
        )
    return _sym(np.linalg.inv(F))


def pose_crlb(
    x_planned: np.ndarray, T_planned_actual: np.ndarray, info_planned: np.ndarray, info_actual: np.ndarray
) -> np.ndarray:
    """The Cramér-Rao bound (6, 6) on the covariance of ``xi`` (mm², mm rad, rad²).

    See :func:`pose_information` for the parameters.
    """
    return crlb_from_information(pose_information(x_planned, T_planned_actual, info_planned, info_actual))


def error_bounds(cov_xi: np.ndarray, T_planned_actual: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Covariances of the translation and rotation errors implied by a covariance of ``xi``.

    Parameters
    ----------
    cov_xi : (6, 6) float
        Covariance (or bound) of the left perturbation.
    T_planned_actual : (4, 4) float
        Where it is evaluated (the truth for a bound).

    Returns
    -------
    cov_t : (3, 3) float, mm²
        Of ``t_hat - t_true``: ``G cov_xi G^T`` with ``G = [I, -skew(t)]``.
    cov_r : (3, 3) float, rad²
        Of ``omega = log(R_true R_hat^T)``: ``cov_xi[3:, 3:]``.
    """
    C = np.asarray(cov_xi, dtype=float)
    t = np.asarray(T_planned_actual, dtype=float)[:3, 3]
    G = np.hstack([np.eye(3), -skew(t)])
    return _sym(G @ C @ G.T), _sym(C[3:, 3:])


def pose_errors(T_true: np.ndarray, T_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Errors of estimates against the truth.

    Parameters
    ----------
    T_true : (4, 4) float
    T_hat : (M, 4, 4) or (4, 4) float

    Returns
    -------
    e_t : (M, 3) float, mm
        ``t_hat - t_true``.
    e_r : (M, 3) float, rad
        ``log_so3(R_true R_hat^T)``, planned frame.
    xi : (M, 6) float
        ``log_se3(T_true @ inv(T_hat))`` in the decoupled convention:
        ``[t_true - R_d t_hat, e_r]`` with ``R_d = R_true R_hat^T``.
    """
    T_hat = np.asarray(T_hat, dtype=float)
    if T_hat.ndim == 2:
        T_hat = T_hat[None]
    T_true = np.asarray(T_true, dtype=float)
    Rd = T_true[:3, :3] @ np.transpose(T_hat[:, :3, :3], (0, 2, 1))
    e_r = log_so3(Rd)
    t_hat = T_hat[:, :3, 3]
    e_t = t_hat - T_true[:3, 3]
    rho = T_true[:3, 3] - np.einsum("mij,mj->mi", Rd, t_hat)
    return e_t, e_r, np.concatenate([rho, e_r], axis=1)


def efficiency(crlb_var: np.ndarray, mse: np.ndarray) -> np.ndarray:
    """``CRLB / MSE`` element-wise (per axis, or of traces); NaN where the MSE is 0 or not finite."""
    crlb_var = np.asarray(crlb_var, dtype=float)
    mse = np.asarray(mse, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where((mse > 0) & np.isfinite(mse), crlb_var / mse, np.nan)
    return out


def nees(xi: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared ``xi^T cov^-1 xi`` per trial.

    Parameters
    ----------
    xi : (M, d) float
        Errors (for the pose: the left perturbation, mm then rad).
    cov : (M, d, d) or (d, d) float
        The covariance each estimate reports.

    Returns
    -------
    (M,) float
        NaN where ``cov`` is singular or not finite.
    """
    xi = np.atleast_2d(np.asarray(xi, dtype=float))
    cov = np.asarray(cov, dtype=float)
    if cov.ndim == 2:
        cov = np.broadcast_to(cov, (len(xi),) + cov.shape)
    out = np.full(len(xi), np.nan)
    good = np.all(np.isfinite(cov), axis=(1, 2)) & np.all(np.isfinite(xi), axis=1)
    if np.any(good):
        try:
            sol = np.linalg.solve(cov[good], xi[good][..., None])[..., 0]
            out[good] = np.einsum("mi,mi->m", xi[good], sol)
        except np.linalg.LinAlgError:
            for k in np.flatnonzero(good):
                try:
                    out[k] = float(xi[k] @ np.linalg.solve(cov[k], xi[k]))
                except np.linalg.LinAlgError:
                    pass
    return out


def nees_band(n_trials: int, dof: int = POSE_DOF, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the *average* NEES of ``n_trials`` honest estimates.

    ``n * mean(NEES)`` is chi-square with ``n * dof`` degrees of freedom.

    Returns
    -------
    lo, hi : float
        ``chi2.ppf((1 -+ probability) / 2, n dof) / n``.
    """
    if n_trials < 1:
        return float("nan"), float("nan")
    a = (1.0 - probability) / 2.0
    k = n_trials * dof
    return float(chi2.ppf(a, k) / n_trials), float(chi2.ppf(1.0 - a, k) / n_trials)


def nees_consistency(nees_values: np.ndarray, dof: int = POSE_DOF, probability: float = 0.95) -> dict:
    """Chi-square consistency test of reported covariances.

    Parameters
    ----------
    nees_values : (M,) float
        Per-trial NEES; non-finite entries are ignored.
    dof : int
    probability : float

    Returns
    -------
    dict
        ``mean``, ``lo``, ``hi`` (the band of the mean), ``ok`` (mean inside
        the band), ``n``, ``fraction_outside`` (of single trials outside
        their own two-sided ``probability`` interval; about ``1 - probability``
        when honest).
    """
    v = np.asarray(nees_values, dtype=float)
    v = v[np.isfinite(v)]
    n = len(v)
    lo, hi = nees_band(n, dof, probability)
    mean = float(v.mean()) if n else float("nan")
    a = (1.0 - probability) / 2.0
    single_lo, single_hi = chi2.ppf(a, dof), chi2.ppf(1.0 - a, dof)
    frac = float(np.mean((v < single_lo) | (v > single_hi))) if n else float("nan")
    return {"mean": mean, "lo": lo, "hi": hi, "ok": bool(n and lo <= mean <= hi), "n": n, "fraction_outside": frac}
