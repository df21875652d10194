"""Estimators of the base displacement ``T_planned_actual`` from paired 3-D points.

Grid point ``i`` is measured twice: ``p_planned[i]`` in the planned base frame
and ``p_actual[i]`` in the actual base frame, with (paper eq 3)::

    p_planned[i] = T_planned_actual @ p_actual[i]

All functions are pure functions of arrays (mm, rad) and return an
:class:`EstimateResult`, in the style of scikit-image's transform estimators.
Three methods are provided:

* :func:`estimate_paper_gauss_newton` -- the paper's section 3.1, exactly:
  Gauss-Newton on the ZYX Euler pose vector ``x = [p, phi, theta, psi]``
  (eqs 4-6) with the damping factor ``beta``.
* :func:`estimate_closed_form` -- Horn / Umeyama / Kabsch without scale, by SVD,
  with the reflection fix; optional per-point scalar weights.
* :func:`estimate_weighted` -- maximum likelihood under anisotropic point
  covariances on *both* point sets, Levenberg-Marquardt on the left
  perturbation ``xi`` of ``docs/conventions.md``, robust loss, Mahalanobis
  outlier rejection and a covariance of the result.

:func:`estimate` dispatches between them.

Covariance convention
---------------------
Every ``EstimateResult.covariance`` is the (6, 6) covariance of the left,
planned-frame perturbation ``xi = [rho, omega]`` (mm, rad) with
``T_true = exp_se3(xi) @ T_hat`` and the *decoupled*
``exp_se3(xi) = make_T(exp_so3(omega), rho)`` (``cameras.transforms``). Hence::

    T_true = [R_d R_hat,  R_d t_hat + rho],   R_d = exp_so3(omega)

so to first order the estimated translation is off by ``rho + omega x t_hat``,
not by ``rho`` alone (the two agree when ``t_hat`` is small). The error of an
estimate against a known truth, in the same coordinates, is
``log_se3(T_true @ invert_T(T_hat))``.

Failures
--------
Inputs that cannot define a rigid transform raise
:class:`DegenerateGeometryError` (a ``ValueError``) with a message saying what
to fix; shape mismatches raise ``ValueError``. No estimator returns a transform
from a rank-deficient problem.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from cameras.transforms import (
    R_to_euler_zyx,
    R_to_quat,
    T_from_vec6,
    apply_T,
    check_rigid,
    exp_se3,
    make_T,
    skew,
    vec6_from_T,
)

__all__ = [
    "COINCIDENT_ATOL_MM",
    "COLLINEAR_RTOL",
    "JACOBIAN_RCOND",
    "OUTLIER_THRESHOLD",
    "DEFAULT_F_SCALE",
    "PRACTICAL_TOL_MM",
    "PRACTICAL_TOL_RAD",
    "EstimateResult",
    "DegenerateGeometryError",
    "check_point_pairs",
    "euler_zyx_partials",
    "euler_zyx_rate_matrix",
    "euler_cov_to_xi_cov",
    "paper_residual_and_jacobian",
    "residual_jacobian_xi",
    "whitened_residuals_and_jacobian",
    "estimate_paper_gauss_newton",
    "estimate_closed_form",
    "estimate_weighted",
    "estimate",
]

#: A point set whose RMS spread about its centroid is below this (mm) is
#: "coincident": it cannot fix a rotation.
COINCIDENT_ATOL_MM = 1e-6

#: A point set is "collinear" when the RMS distance of its points from their
#: best-fit line, ``sqrt((s2^2 + s3^2) / N)`` with ``s1 >= s2 >= s3`` the
#: singular values of the centred (N, 3) cloud, is below ``COLLINEAR_RTOL``
#: times its RMS extent along that line, ``s1 / sqrt(N)``. With 1e-3, points
#: spanning 100 mm must stand at least ~0.1 mm (RMS) off a line: below that the
#: rotation about the line is fixed by a lever arm comparable to the
#: measurement noise of the rig. Planar sets (``s3 = 0``) are fine.
COLLINEAR_RTOL = 1e-3

#: A (3N, 6) Jacobian whose smallest singular value is below ``JACOBIAN_RCOND``
#: times its largest is treated as rank deficient (its normal matrix then has a
#: condition number above 1e16, i.e. is singular in double precision).
JACOBIAN_RCOND = 1e-8

#: Mahalanobis distance above which a pair is flagged as an outlier by
#: :func:`estimate_weighted`: ``sqrt(chi2.ppf(0.999, 3))`` ~= 4.03, so an
#: inlier pair with correct covariances is rejected with probability 1e-3.
OUTLIER_THRESHOLD = 4.0331422236561565  # sqrt(scipy.stats.chi2.ppf(0.999, 3)); a literal keeps scipy.stats out of start-up

#: Default robust-loss scale of :func:`estimate_weighted`, in whitened
#: (Mahalanobis) units: ``sqrt(chi2.ppf(0.95, 3))`` ~= 2.80, so 95 % of the
#: inliers sit in the quadratic part of the loss and keep full weight.
DEFAULT_F_SCALE = 2.7954834829151074  # sqrt(scipy.stats.chi2.ppf(0.95, 3))

#: "Practical" convergence of the paper's Gauss-Newton: the first iteration
#: whose step is below this in translation (mm) ...
PRACTICAL_TOL_MM = 0.1
#: ... and below this in the Euler angles (rad). With ``beta`` the remaining
#: error after such a step is about ``(1 - beta) / beta`` times the step
#: (1/3 for beta = 0.75): <= 0.033 mm and 3.3e-4 rad, below the noise of the
#: grid measurements.
PRACTICAL_TOL_RAD = 1e-3

_EX, _EY, _EZ = np.eye(3)
_SKEW_EX, _SKEW_EY, _SKEW_EZ = skew(_EX), skew(_EY), skew(_EZ)
_LOSSES = ("linear", "huber", "cauchy")


class DegenerateGeometryError(ValueError):
    """The point pairs cannot determine a rigid transform (too few, collinear,
    coincident, non-finite, or a rank-deficient normal matrix)."""


@dataclass(frozen=True, eq=False)
class EstimateResult:
    """Result of a base-displacement estimation.

    Attributes
    ----------
    T_planned_actual : (4, 4) float
        Estimated pose of the actual base in the planned base frame.
    covariance : (6, 6) float
        Covariance of the left perturbation ``xi = [rho, omega]`` with
        ``T = exp_se3(xi) @ T_planned_actual``, order ``[x, y, z, rx, ry, rz]``,
        mm^2 / mm rad / rad^2 (see the module docstring).
    residuals_mm : (N, 3) float, mm, planned frame
        ``p_planned - T_planned_actual @ p_actual`` for every pair.
    residual_norms_mm : (N,) float, mm
        Euclidean norms of ``residuals_mm``.
    mahalanobis : (N,) float or None
        ``sqrt(r_i^T S_i^-1 r_i)`` with ``S_i`` the residual covariance at the
        solution; ``None`` for unweighted methods (no covariances given).
    inliers : (N,) bool
        Pairs used in the final solve.
    iterations : int
        Iterations performed (0 for the closed form).
    converged : bool
        Whether the method's stopping test was met (always True for the
        closed form).
    history : list of (6,) float
        Paper's eq 2 pose vector ``[x, y, z, phi, theta, psi]`` (mm, rad, ZYX)
        of the initial guess (entry 0) and after each iteration.
    cost_history : list of float
        ``cost`` at each entry of ``history``.
    method : str
        ``'paper'``, ``'closed-form'`` or ``'weighted'``.
    cost : float
        Final value of the method's objective: ``0.5 * sum |r_i|^2`` (mm^2) for
        ``'paper'``, ``0.5 * sum w_i |r_i|^2`` for ``'closed-form'``, and the
        robustified ``0.5 * sum rho(d_i^2)`` over the inliers (dimensionless)
        for ``'weighted'``.
    info : dict
        Method-specific diagnostics (e.g. ``iterations_practical`` for the
        paper's method, ``n_outliers`` for the weighted one).
    """

    T_planned_actual: np.ndarray
    covariance: np.ndarray
    residuals_mm: np.ndarray
    residual_norms_mm: np.ndarray
    mahalanobis: np.ndarray | None
    inliers: np.ndarray
    iterations: int
    converged: bool
    history: list
    cost_history: list
    method: str
    cost: float
    info: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        for name in ("T_planned_actual", "covariance", "residuals_mm", "residual_norms_mm", "mahalanobis", "inliers"):
            a = getattr(self, name)
            if a is None:
                continue
            a = np.array(a, copy=True)
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @property
    def translation_mm(self) -> np.ndarray:
        """(3,) float, mm: origin of the actual base in the planned frame."""
        return self.T_planned_actual[:3, 3].copy()

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float: ``R_planned_actual``."""
        return self.T_planned_actual[:3, :3].copy()

    @property
    def euler_zyx(self) -> np.ndarray:
        """(3,) float, rad: ZYX Euler angles ``[phi, theta, psi]`` of the rotation."""
        return R_to_euler_zyx(self.T_planned_actual[:3, :3])

    @property
    def quaternion_wxyz(self) -> np.ndarray:
        """(4,) float: unit quaternion ``[w, x, y, z]``, ``w >= 0``, of the rotation."""
        return R_to_quat(self.T_planned_actual[:3, :3])

    @property
    def std(self) -> np.ndarray:
        """(6,) float: ``sqrt(diag(covariance))``, mm then rad."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))


# --------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------


def _as_points(p, name: str) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array of points in mm, got shape {p.shape}")
    return p


def _cloud_degeneracy(p: np.ndarray, name: str) -> str | None:
    """Return a description of why ``p`` (N, 3) cannot fix a rotation, or None."""
    n = len(p)
    c = p - p.mean(axis=0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    extent = s[0] / np.sqrt(n)
    off_line = np.sqrt(s[1] ** 2 + s[2] ** 2) / np.sqrt(n)
    if extent < COINCIDENT_ATOL_MM:
        return (
            f"{name}: all {n} points coincide (RMS spread {extent:.3g} mm); "
            "need at least 3 non-collinear grid points spread over the workspace"
        )
    if off_line < COLLINEAR_RTOL * extent:
        return (
            f"need at least 3 non-collinear grid points; got {n} points in {name} spread "
            f"{off_line:.3g} mm (RMS) off a line {np.ptp(c @ vt[0]):.4g} mm long "
            f"(threshold {COLLINEAR_RTOL:g} x extent); add grid points off that line"
        )
    return None


def check_point_pairs(p_planned, p_actual) -> tuple[np.ndarray, np.ndarray]:
    """Validate paired points and return them as float64 arrays.

    Parameters
    ----------
    p_planned : (N, 3) array_like, mm, planned frame
    p_actual : (N, 3) array_like, mm, actual frame

    Returns
    -------
    p_planned, p_actual : (N, 3) float64

    Raises
    ------
    ValueError
        Wrong shapes, or the two sets do not pair point for point.
    DegenerateGeometryError
        NaN/inf values, fewer than 3 pairs, or either set (nearly) coincident
        or collinear (see ``COINCIDENT_ATOL_MM`` and ``COLLINEAR_RTOL``).
    """
    pp = _as_points(p_planned, "p_planned")
    pa = _as_points(p_actual, "p_actual")
    if pp.shape != pa.shape:
        raise ValueError(
            f"p_planned and p_actual must pair point for point: got {len(pp)} and {len(pa)} points"
        )
    for name, p in (("p_planned", pp), ("p_actual", pa)):
        bad = ~np.all(np.isfinite(p), axis=1)
        if bad.any():
            rows = np.flatnonzero(bad).tolist()
            raise DegenerateGeometryError(
                f"{name} has NaN or infinite coordinates at rows {rows[:10]}{'...' if len(rows) > 10 else ''}; "
                "drop those pairs from both sets before estimating"
            )
    if len(pp) < 3:
        raise DegenerateGeometryError(
            f"need at least 3 non-collinear grid points; got {len(pp)} point pair(s)"
        )
    for name, p in (("p_planned", pp), ("p_actual", pa)):
        why = _cloud_degeneracy(p, name)
        if why is not None:
            raise DegenerateGeometryError(why)
    return pp, pa


def _check_jacobian_rank(J: np.ndarray, what: str, hint: str = "", s: np.ndarray | None = None) -> None:
    if s is None:
        s = np.linalg.svd(J, compute_uv=False)
    if not np.all(np.isfinite(s)) or s[-1] < JACOBIAN_RCOND * s[0]:
        ratio = s[-1] / s[0] if s[0] > 0 else 0.0
        raise DegenerateGeometryError(
            f"{what} is rank deficient (singular-value ratio {ratio:.3g} < {JACOBIAN_RCOND:g}): "
            f"the pose is not determined by these points{hint}"
        )


def _check_H_rank(H: np.ndarray, what: str) -> None:
    # H = A^T A, so its singular values are those of A squared.
    w = np.linalg.eigvalsh(0.5 * (H + H.T))
    if not np.all(np.isfinite(w)) or w[0] <= (JACOBIAN_RCOND**2) * w[-1]:
        raise DegenerateGeometryError(
            f"{what} normal matrix is rank deficient (eigenvalue ratio {w[0] / w[-1] if w[-1] > 0 else 0:.3g}): "
            "the pose is not determined by these points and weights; add well-spread, "
            "non-collinear grid points or check the covariances"
        )


# --------------------------------------------------------------------------
# ZYX Euler angles (paper's eq 2)
# --------------------------------------------------------------------------


def euler_zyx_partials(phi_zyx) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rotation ``R = Rz(phi) Ry(theta) Rx(psi)`` and its analytic partials.

    Parameters
    ----------
    phi_zyx : (3,) float, rad
        ``[phi, theta, psi]``.

    Returns
    -------
    R, dR_dphi, dR_dtheta, dR_dpsi : (3, 3) float
        ``dR/dphi = skew(e_z) R``, ``dR/dtheta = Rz skew(e_y) Ry Rx``,
        ``dR/dpsi = R skew(e_x)``.
    """
    a, b, c = np.asarray(phi_zyx, dtype=float).reshape(3)
    # elementary rotations written out (the same R as cameras.transforms.euler_zyx_to_R,
    # which a test checks; scipy's per-call overhead dominated the iteration)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cc, -sc], [0.0, sc, cc]])
    R = Rz @ Ry @ Rx
    return R, _SKEW_EZ @ R, Rz @ _SKEW_EY @ Ry @ Rx, R @ _SKEW_EX


def euler_zyx_rate_matrix(phi_zyx) -> np.ndarray:
    """Map ZYX Euler-angle rates to the spatial (planned-frame) angular velocity.

    For ``R = Rz(phi) Ry(theta) Rx(psi)``, ``dR R^T = skew(omega)`` with
    ``omega = E @ [dphi, dtheta, dpsi]`` and::

        E = [e_z, Rz(phi) e_y, Rz(phi) Ry(theta) e_x]
          = [[0, -sin(phi), cos(phi) cos(theta)],
             [0,  cos(phi), sin(phi) cos(theta)],
             [1,  0,        -sin(theta)        ]]

    ``E`` is singular at ``theta = +-pi/2`` (gimbal lock).

    Parameters
    ----------
    phi_zyx : (3,) float, rad

    Returns
    -------
    E : (3, 3) float
    """
    a, b, _ = np.asarray(phi_zyx, dtype=float).reshape(3)
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    return np.array([[0.0, -sa, ca * cb], [0.0, ca, sa * cb], [1.0, 0.0, -sb]])


def euler_cov_to_xi_cov(x: np.ndarray, cov_x: np.ndarray) -> np.ndarray:
    """Map a covariance of the paper's pose vector to the ``xi`` convention.

    With ``x = [t, Phi]`` and ``T = exp_se3(xi) @ T(x)``, a small change
    ``dx = [dt, dPhi]`` corresponds to ``omega = E(Phi) dPhi`` and (since the
    decoupled left perturbation moves the translation by ``rho + omega x t``)
    ``rho = dt + skew(t) @ omega``. Hence ``xi = M dx`` with::

        M = [[I, skew(t) E],
             [0, E        ]]

    and ``cov_xi = M cov_x M^T``.

    Parameters
    ----------
    x : (6,) float
        ``[x, y, z, phi, theta, psi]`` (mm, rad).
    cov_x : (6, 6) float
        Covariance of ``x`` (mm^2, mm rad, rad^2).

    Returns
    -------
    cov_xi : (6, 6) float
    """
    x = np.asarray(x, dtype=float).reshape(6)
    E = euler_zyx_rate_matrix(x[3:])
    M = np.eye(6)
    M[:3, 3:] = skew(x[:3]) @ E
    M[3:, 3:] = E
    C = M @ np.asarray(cov_x, dtype=float) @ M.T
    return 0.5 * (C + C.T)


# --------------------------------------------------------------------------
# the paper's Gauss-Newton (section 3.1, eqs 4-6)
# --------------------------------------------------------------------------


def paper_residual_and_jacobian(x, p_planned, p_actual) -> tuple[np.ndarray, np.ndarray]:
    """The paper's residual ``f`` (eq 4) and Jacobian ``J_f`` (eq 5).

    Parameters
    ----------
    x : (6,) float
        ``[x, y, z, phi, theta, psi]`` (mm, rad, ZYX).
    p_planned : (N, 3) float, mm, planned frame
    p_actual : (N, 3) float, mm, actual frame

    Returns
    -------
    f : (3N,) float, mm
        Stacked ``p_planned_i - p - R p_actual_i``.
    J : (3N, 6) float
        ``[df/dp, df/dPhi]`` with ``df/dp = -[I ... I]^T`` and
        ``df/dPhi = -[dR/dphi p_i, dR/dtheta p_i, dR/dpsi p_i]`` (mm / rad).
    """
    x = np.asarray(x, dtype=float).reshape(6)
    n = len(p_actual)
    R, *dRs = euler_zyx_partials(x[3:])
    f = (p_planned - x[:3] - p_actual @ R.T).ravel()
    J = np.empty((3 * n, 6))
    J[:, :3] = -np.tile(np.eye(3), (n, 1))
    for j, dR in enumerate(dRs):
        J[:, 3 + j] = -(p_actual @ dR.T).ravel()
    return f, J


def estimate_paper_gauss_newton(
    p_planned,
    p_actual,
    *,
    beta: float = 0.75,
    x0=None,
    tol: float = 1e-10,
    max_iter: int = 100,
    practical_tol_mm: float = PRACTICAL_TOL_MM,
    practical_tol_rad: float = PRACTICAL_TOL_RAD,
) -> EstimateResult:
    """The paper's Gauss-Newton estimate of ``T_planned_actual`` (section 3.1).

    Unknown ``x = [p_bb1, Phi_bb1] = [x, y, z, phi, theta, psi]`` (eq 2, mm and
    ZYX Euler angles in rad, ``R = Rz(phi) Ry(theta) Rx(psi)``); residual ``f``
    eq 4; Jacobian eq 5 (analytic, :func:`paper_residual_and_jacobian`);
    update eq 6::

        x(k+1) = x(k) - beta * pinv(J_f(k)) @ f(k)

    Because the update is a damped Gauss-Newton step, the error contracts by
    about ``1 - beta`` per iteration (0.25 for the paper's 0.75) near the
    solution: convergence is linear, not quadratic, unless ``beta = 1``.

    Two convergence tests are reported:

    * ``converged`` / ``iterations``: the *exact* test of the paper's scheme,
      the step norm ``|beta pinv(J) f|`` (mixed mm and rad) falls below ``tol``.
    * ``info['iterations_practical']``: the first iteration whose step is below
      ``practical_tol_mm`` in translation *and* ``practical_tol_rad`` in the
      angles (defaults 0.1 mm and 1e-3 rad): the remaining error is then about
      ``(1 - beta)/beta`` of that step, below the measurement noise. ``None``
      if never reached.

    Parameters
    ----------
    p_planned : (N, 3) array_like, mm, planned frame
    p_actual : (N, 3) array_like, mm, actual frame
    beta : float
        Step factor of eq 6, > 0.
    x0 : (6,) array_like, optional
        Initial pose vector; zeros (the planned base) by default.
    tol : float
        Exact stopping threshold on the step norm.
    max_iter : int
        Maximum number of iterations.
    practical_tol_mm, practical_tol_rad : float
        Thresholds of the practical convergence test.

    Returns
    -------
    EstimateResult
        ``method='paper'``. ``covariance`` is ``sigma^2 (J^T J)^-1`` at the
        solution with ``sigma^2 = |f|^2 / (3N - 6)``, mapped from ``x`` to
        ``xi`` by :func:`euler_cov_to_xi_cov`. ``mahalanobis`` is None.
        ``history`` holds the unwrapped iterates ``x(k)`` of eq 6.

    Raises
    ------
    DegenerateGeometryError
        Bad point geometry (see :func:`check_point_pairs`), or a rank-deficient
        ``J_f`` at some iterate (e.g. gimbal lock, ``theta = +-pi/2``).
    """
    pp, pa = check_point_pairs(p_planned, p_actual)
    if not beta > 0:
        raise ValueError(f"beta must be > 0, got {beta}")
    x = np.zeros(6) if x0 is None else np.asarray(x0, dtype=float).reshape(6).copy()
    if not np.all(np.isfinite(x)):
        raise ValueError(f"x0 must be finite, got {x}")
    n = len(pp)
    hint = (
        "; the ZYX Euler angles are singular at theta = +-pi/2 (gimbal lock): "
        "use method='closed-form' or 'weighted', which do not use Euler angles"
    )

    f, J = paper_residual_and_jacobian(x, pp, pa)
    history = [x.copy()]
    cost_history = [0.5 * float(f @ f)]
    step_norms: list[float] = []
    iterations_practical = None
    converged = False
    k = 0
    for k in range(1, max_iter + 1):
        U, sv, Vt = np.linalg.svd(J, full_matrices=False)
        _check_jacobian_rank(J, f"the paper's Jacobian J_f at iteration {k}", hint, sv)
        step = beta * (Vt.T @ ((U.T @ f) / sv))  # = beta * pinv(J) @ f, eq 6
        x = x - step
        f, J = paper_residual_and_jacobian(x, pp, pa)
        history.append(x.copy())
        cost_history.append(0.5 * float(f @ f))
        step_norms.append(float(np.linalg.norm(step)))
        if (
            iterations_practical is None
            and np.linalg.norm(step[:3]) < practical_tol_mm
            and np.linalg.norm(step[3:]) < practical_tol_rad
        ):
            iterations_practical = k
        if step_norms[-1] < tol:
            converged = True
            break
    if not np.all(np.isfinite(x)):
        raise DegenerateGeometryError("the paper's Gauss-Newton diverged to non-finite values; check the inputs")

    _check_jacobian_rank(J, "the paper's Jacobian J_f at the solution", hint)
    T = T_from_vec6(x)
    r = pp - apply_T(T, pa)
    dof = 3 * n - 6
    sigma2 = float(f @ f) / dof
    cov_x = sigma2 * np.linalg.inv(J.T @ J)
    cov = euler_cov_to_xi_cov(x, cov_x)
    return EstimateResult(
        T_planned_actual=T,
        covariance=cov,
        residuals_mm=r,
        residual_norms_mm=np.linalg.norm(r, axis=1),
        mahalanobis=None,
        inliers=np.ones(n, dtype=bool),
        iterations=k,
        converged=converged,
        history=history,
        cost_history=cost_history,
        method="paper",
        cost=cost_history[-1],
        info={
            "iterations_practical": iterations_practical,
            "practical_tol_mm": practical_tol_mm,
            "practical_tol_rad": practical_tol_rad,
            "step_norms": step_norms,
            "sigma2_mm2": sigma2,
            "beta": beta,
        },
    )


# --------------------------------------------------------------------------
# closed form (Horn / Umeyama / Kabsch, no scale)
# --------------------------------------------------------------------------


def residual_jacobian_xi(T_planned_actual, p_actual) -> np.ndarray:
    """Jacobian of ``r_i = p_planned_i - T p_actual_i`` w.r.t. the left perturbation.

    For ``T(xi) = exp_se3(xi) @ T_hat`` with the decoupled ``exp_se3``,
    ``T(xi) p = R_d q + rho`` where ``q = T_hat p`` and ``R_d = exp_so3(omega)``
    (the translation of ``T_hat`` is rotated by ``R_d``, ``rho`` is not), so at
    ``xi = 0``::

        d r_i / d rho   = -I
        d r_i / d omega = -d(R_d q_i)/d omega = +skew(q_i)

    i.e. ``d r_i / d xi = -[I, -skew(T_hat p_actual_i)]``.

    Parameters
    ----------
    T_planned_actual : (4, 4) float
        The linearisation point ``T_hat``.
    p_actual : (N, 3) float, mm, actual frame

    Returns
    -------
    J : (N, 3, 6) float
    """
    q = apply_T(T_planned_actual, np.asarray(p_actual, dtype=float))
    n = len(q)
    J = np.zeros((n, 3, 6))
    J[:, :, :3] = -np.eye(3)
    # skew(q) for every row
    J[:, 0, 4], J[:, 0, 5] = -q[:, 2], q[:, 1]
    J[:, 1, 3], J[:, 1, 5] = q[:, 2], -q[:, 0]
    J[:, 2, 3], J[:, 2, 4] = -q[:, 1], q[:, 0]
    return J


def _covariance_from_unit_weight(T, pp, pa, w) -> tuple[np.ndarray, float]:
    """``sigma^2 (sum w_i J_i^T J_i)^-1`` with ``sigma^2 = sum w_i |r_i|^2 / (3N' - 6)``."""
    J = residual_jacobian_xi(T, pa)
    r = pp - apply_T(T, pa)
    H = np.einsum("n,nij,nik->jk", w, J, J)
    _check_H_rank(H, "the closed-form")
    n_eff = int(np.count_nonzero(w > 0))
    sigma2 = float(np.einsum("n,ni,ni->", w, r, r)) / (3 * n_eff - 6)
    C = sigma2 * np.linalg.inv(H)
    return 0.5 * (C + C.T), sigma2


def _kabsch(pp: np.ndarray, pa: np.ndarray, w: np.ndarray) -> np.ndarray:
    ws = w / w.sum()
    ca = ws @ pa
    cp = ws @ pp
    H = (pa - ca).T @ (ws[:, None] * (pp - cp))  # sum w (a - ca)(p - cp)^T
    U, S, Vt = np.linalg.svd(H)
    if S[1] < COLLINEAR_RTOL**2 * S[0] or S[0] <= 0:
        raise DegenerateGeometryError(
            "the weighted cross-covariance of the point sets has rank < 2 "
            f"(singular values {S.tolist()}): need at least 3 non-collinear grid points "
            "with positive weight"
        )
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    R = Vt.T @ D @ U.T
    return make_T(R, cp - R @ ca)


def estimate_closed_form(p_planned, p_actual, weights=None) -> EstimateResult:
    """Least-squares rigid transform in closed form (Horn / Umeyama / Kabsch, no scale).

    Minimises ``sum_i w_i |p_planned_i - R p_actual_i - t|^2`` exactly: with
    weighted centroids ``c_p``, ``c_a`` and ``H = sum w_i (a_i - c_a)(p_i - c_p)^T
    = U S V^T``, ``R = V diag(1, 1, det(V U^T)) U^T`` (the reflection fix) and
    ``t = c_p - R c_a``. Valid for any rotation, including 180 degrees.

    Parameters
    ----------
    p_planned : (N, 3) array_like, mm, planned frame
    p_actual : (N, 3) array_like, mm, actual frame
    weights : (N,) array_like, optional
        Non-negative per-pair scalar weights (e.g. ``1 / variance``); only
        their ratios matter. Uniform by default.

    Returns
    -------
    EstimateResult
        ``method='closed-form'``, ``iterations=0``, ``converged=True``.
        ``covariance`` is ``sigma^2 (sum w_i J_i^T J_i)^-1`` with ``J_i`` from
        :func:`residual_jacobian_xi` and the unit-weight variance
        ``sigma^2 = sum w_i |r_i|^2 / (3N - 6)`` (N counting positive weights).
        ``mahalanobis`` is None; ``inliers`` marks the positive weights.

    Raises
    ------
    DegenerateGeometryError
        See :func:`check_point_pairs`; also fewer than 3 positive weights or a
        rank-deficient weighted geometry.
    ValueError
        Weights of the wrong shape, negative or non-finite.
    """
    pp, pa = check_point_pairs(p_planned, p_actual)
    n = len(pp)
    if weights is None:
        w = np.ones(n)
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != (n,):
            raise ValueError(f"weights must have shape ({n},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError("weights must be finite and non-negative")
        pos = w > 0
        if np.count_nonzero(pos) < 3:
            raise DegenerateGeometryError(
                f"need at least 3 non-collinear grid points with positive weight; got {np.count_nonzero(pos)}"
            )
        if not pos.all():
            check_point_pairs(pp[pos], pa[pos])
        w = w / w.max()
    T = _kabsch(pp, pa, w)
    cov, sigma2 = _covariance_from_unit_weight(T, pp, pa, w)
    r = pp - apply_T(T, pa)
    w_user = w if weights is None else np.asarray(weights, dtype=float)
    cost = 0.5 * float(np.einsum("n,ni,ni->", w_user, r, r))
    return EstimateResult(
        T_planned_actual=T,
        covariance=cov,
        residuals_mm=r,
        residual_norms_mm=np.linalg.norm(r, axis=1),
        mahalanobis=None,
        inliers=w > 0,
        iterations=0,
        converged=True,
        history=[vec6_from_T(T)],
        cost_history=[cost],
        method="closed-form",
        cost=cost,
        info={"sigma2_mm2": sigma2},
    )


# --------------------------------------------------------------------------
# weighted maximum likelihood (anisotropic covariances on both sets)
# --------------------------------------------------------------------------


def _as_covs(C, n: int, name: str) -> np.ndarray:
    if C is None:
        return np.zeros((n, 3, 3))
    C = np.asarray(C, dtype=float)
    if C.shape == (3, 3):
        C = np.broadcast_to(C, (n, 3, 3))
    if C.shape != (n, 3, 3):
        raise ValueError(f"{name} must have shape ({n}, 3, 3) or (3, 3) (mm^2), got {C.shape}")
    if not np.all(np.isfinite(C)):
        raise ValueError(f"{name} contains NaN or infinity")
    asym = np.abs(C - np.swapaxes(C, 1, 2)).max(axis=(1, 2))
    scale = np.abs(C).max(axis=(1, 2))
    bad = asym > 1e-9 * np.maximum(scale, 1e-300)
    if bad.any():
        raise ValueError(f"{name} must be symmetric; not at rows {np.flatnonzero(bad)[:10].tolist()}")
    return 0.5 * (C + np.swapaxes(C, 1, 2))


def _residual_cholesky(R: np.ndarray, Cp: np.ndarray, Ca: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors of ``S_i = Cp_i + R Ca_i R^T``, (N, 3, 3)."""
    S = Cp + np.einsum("ij,njk,lk->nil", R, Ca, R)
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        bad = [i for i in range(len(S)) if np.linalg.eigvalsh(S[i])[0] <= 0]
        raise ValueError(
            f"residual covariance cov_planned_i + R cov_actual_i R^T is not positive definite at rows "
            f"{bad[:10]}; give every pair a positive definite covariance (at least one of the two sets)"
        ) from None


def whitened_residuals_and_jacobian(T_planned_actual, p_planned, p_actual, L) -> tuple[np.ndarray, np.ndarray]:
    """Whitened residuals and their Jacobian w.r.t. the left perturbation.

    ``e_i = L_i^-1 r_i`` with ``r_i = p_planned_i - T p_actual_i`` and ``L_i``
    the (frozen) lower Cholesky factor of the residual covariance ``S_i``;
    ``A_i = L_i^-1 d r_i/d xi`` (see :func:`residual_jacobian_xi`). The
    estimator re-evaluates ``L`` at every iterate (with the current ``R``) but
    treats it as constant when linearising, as in iteratively re-weighted
    least squares; the extra terms of ``dS/dR`` have zero mean at the truth.

    Parameters
    ----------
    T_planned_actual : (4, 4) float
    p_planned, p_actual : (N, 3) float, mm
    L : (N, 3, 3) float
        Lower Cholesky factors of ``S_i`` (mm).

    Returns
    -------
    e : (N, 3) float, dimensionless
    A : (N, 3, 6) float, per mm / per rad
    """
    r = np.asarray(p_planned, dtype=float) - apply_T(T_planned_actual, p_actual)
    J = residual_jacobian_xi(T_planned_actual, p_actual)
    e = np.linalg.solve(L, r[..., None])[..., 0]
    A = np.linalg.solve(L, J)
    return e, A


def _rho(z: np.ndarray, loss: str) -> tuple[np.ndarray, np.ndarray]:
    """Robust loss ``rho(z)`` and ``rho'(z)`` of the squared scaled norm ``z`` (scipy's forms)."""
    if loss == "linear":
        return z, np.ones_like(z)
    if loss == "huber":
        big = z > 1.0
        sz = np.sqrt(np.where(big, z, 1.0))
        return np.where(big, 2.0 * sz - 1.0, z), np.where(big, 1.0 / sz, 1.0)
    if loss == "cauchy":
        return np.log1p(z), 1.0 / (1.0 + z)
    raise ValueError(f"loss must be one of {_LOSSES}, got {loss!r}")


def _lm(pp, pa, Cp, Ca, T, mask, loss, f_scale, max_iter, tol, history, cost_history):
    """Levenberg-Marquardt / IRLS on ``xi`` over the pairs in ``mask``. Returns (T, iterations, converged)."""
    f2 = f_scale**2

    def evaluate(T):
        L = _residual_cholesky(T[:3, :3], Cp, Ca)
        e, A = whitened_residuals_and_jacobian(T, pp, pa, L)
        d2 = np.einsum("ni,ni->n", e, e)
        rho, drho = _rho(d2[mask] / f2, loss)
        return 0.5 * f2 * float(rho.sum()), e, A, drho

    cost, e, A, drho = evaluate(T)
    lam = 1e-4
    converged = False
    it = 0
    em, Am = e[mask], A[mask]
    for it in range(1, max_iter + 1):
        H = np.einsum("n,nij,nik->jk", drho, Am, Am)
        g = np.einsum("n,nij,ni->j", drho, Am, em)
        _check_H_rank(H, f"the weighted estimator's (iteration {it})")
        Hd = np.diag(np.diag(H))
        while True:
            delta = -np.linalg.solve(H + lam * Hd, g)
            small = np.linalg.norm(delta) < tol
            T_new = exp_se3(delta) @ T
            new = evaluate(T_new)
            if new[0] <= cost or small:
                if new[0] <= cost:
                    T = T_new
                    cost, e, A, drho = new
                    em, Am = e[mask], A[mask]
                    lam = max(lam * 0.1, 1e-12)
                break
            lam *= 10.0
            if lam > 1e12:
                small = True
                break
        history.append(vec6_from_T(T))
        cost_history.append(cost)
        if small:
            converged = True
            break
    return T, it, converged, cost


def estimate_weighted(
    p_planned,
    p_actual,
    cov_planned=None,
    cov_actual=None,
    *,
    T0=None,
    loss: str = "huber",
    f_scale: float = DEFAULT_F_SCALE,
    outlier_threshold: float | None = OUTLIER_THRESHOLD,
    max_iter: int = 50,
    tol: float = 1e-10,
) -> EstimateResult:
    """Maximum-likelihood ``T_planned_actual`` under anisotropic point covariances.

    Both point sets are noisy: ``r_i = p_planned_i - T p_actual_i`` has
    covariance ``S_i = cov_planned_i + R cov_actual_i R^T``, re-evaluated with
    the current ``R``. Residuals are whitened with the Cholesky factor ``L_i``
    of ``S_i`` (``e_i = L_i^-1 r_i``, ``d_i = |e_i|`` the Mahalanobis distance)
    and the robust cost ``0.5 f_scale^2 sum_i rho(d_i^2 / f_scale^2)`` is
    minimised by Levenberg-Marquardt (IRLS weights ``rho'``) on the left
    perturbation ``xi`` (``T <- exp_se3(delta) @ T``) with the analytic
    Jacobian of :func:`residual_jacobian_xi`. The start is ``T0`` or the closed
    form weighted by ``1 / trace(S_i)`` (trace is rotation invariant). Then
    pairs with ``d_i > outlier_threshold`` are flagged, excluded and the
    problem is re-solved once from the current estimate.

    Parameters
    ----------
    p_planned : (N, 3) array_like, mm, planned frame
    p_actual : (N, 3) array_like, mm, actual frame
    cov_planned : (N, 3, 3) or (3, 3) array_like, mm^2, planned frame, optional
        Covariance of each ``p_planned_i``; None means exact (zero).
    cov_actual : (N, 3, 3) or (3, 3) array_like, mm^2, actual frame, optional
        Covariance of each ``p_actual_i``; None means exact (zero). At least
        one of the two must make every ``S_i`` positive definite.
    T0 : (4, 4) array_like, optional
        Initial ``T_planned_actual``.
    loss : {'huber', 'linear', 'cauchy'}
        Robust loss on the squared Mahalanobis distance (scipy's definitions).
    f_scale : float
        Loss scale in Mahalanobis units (default ``DEFAULT_F_SCALE`` ~ 2.80).
    outlier_threshold : float or None
        Mahalanobis distance above which a pair is an outlier (default
        ``OUTLIER_THRESHOLD = sqrt(chi2.ppf(0.999, 3))`` ~ 4.03); None
        disables the rejection.
    max_iter : int
        Maximum LM iterations per solve.
    tol : float
        Stop when the LM step norm (mm and rad mixed) is below ``tol``.

    Returns
    -------
    EstimateResult
        ``method='weighted'``. ``covariance = (sum_inliers A_i^T A_i)^-1`` at
        the solution, from the un-robustified whitened Jacobian of the inliers
        (no residual-variance rescaling: the given covariances are taken as
        true). ``mahalanobis`` holds ``d_i`` for every pair at the solution;
        ``inliers`` the pairs used in the final solve;
        ``info['n_outliers']`` their complement's size.

    Raises
    ------
    DegenerateGeometryError
        See :func:`check_point_pairs`; also a rank-deficient normal matrix or
        fewer than 3 / collinear inliers after outlier rejection.
    ValueError
        Bad covariance shapes, asymmetric or not positive definite ``S_i``,
        unknown loss.
    """
    pp, pa = check_point_pairs(p_planned, p_actual)
    n = len(pp)
    if loss not in _LOSSES:
        raise ValueError(f"loss must be one of {_LOSSES}, got {loss!r}")
    if not f_scale > 0:
        raise ValueError(f"f_scale must be > 0, got {f_scale}")
    if cov_planned is None and cov_actual is None:
        raise ValueError(
            "estimate_weighted needs cov_planned and/or cov_actual; "
            "without covariances use estimate_closed_form"
        )
    Cp = _as_covs(cov_planned, n, "cov_planned")
    Ca = _as_covs(cov_actual, n, "cov_actual")
    tr = np.trace(Cp, axis1=1, axis2=2) + np.trace(Ca, axis1=1, axis2=2)
    if np.any(tr <= 0):
        raise ValueError(
            f"pairs {np.flatnonzero(tr <= 0)[:10].tolist()} have zero covariance in both sets; "
            "give every pair a positive definite covariance"
        )
    if T0 is None:
        T = estimate_closed_form(pp, pa, weights=1.0 / tr).T_planned_actual
    else:
        T = check_rigid(T0, "T0")

    history = [vec6_from_T(T)]
    cost_history: list[float] = []
    mask = np.ones(n, dtype=bool)
    # cost of the start, for the record
    L0 = _residual_cholesky(T[:3, :3], Cp, Ca)
    e0, _ = whitened_residuals_and_jacobian(T, pp, pa, L0)
    cost_history.append(0.5 * f_scale**2 * float(_rho(np.einsum("ni,ni->n", e0, e0) / f_scale**2, loss)[0].sum()))

    T, iters, converged, cost = _lm(pp, pa, Cp, Ca, T, mask, loss, f_scale, max_iter, tol, history, cost_history)

    def mahalanobis(T):
        L = _residual_cholesky(T[:3, :3], Cp, Ca)
        e, A = whitened_residuals_and_jacobian(T, pp, pa, L)
        return np.sqrt(np.einsum("ni,ni->n", e, e)), A

    d, A = mahalanobis(T)
    resolved = False
    if outlier_threshold is not None and np.any(d > outlier_threshold):
        mask = d <= outlier_threshold
        n_in = int(mask.sum())
        if n_in < 3:
            raise DegenerateGeometryError(
                f"{n - n_in} of {n} pairs exceed the Mahalanobis outlier threshold {outlier_threshold:.3g}; "
                "fewer than 3 inliers remain: check the covariances (too small?) or the point pairing"
            )
        try:
            check_point_pairs(pp[mask], pa[mask])
        except DegenerateGeometryError as exc:
            raise DegenerateGeometryError(
                f"after rejecting {n - n_in} outlier pair(s) the inliers are degenerate: {exc}"
            ) from None
        T, it2, converged, cost = _lm(pp, pa, Cp, Ca, T, mask, loss, f_scale, max_iter, tol, history, cost_history)
        iters += it2
        resolved = True
        d, A = mahalanobis(T)

    H = np.einsum("nij,nik->jk", A[mask], A[mask])
    _check_H_rank(H, "the weighted estimator's final")
    cov = np.linalg.inv(H)
    cov = 0.5 * (cov + cov.T)
    r = pp - apply_T(T, pa)
    return EstimateResult(
        T_planned_actual=T,
        covariance=cov,
        residuals_mm=r,
        residual_norms_mm=np.linalg.norm(r, axis=1),
        mahalanobis=d,
        inliers=mask,
        iterations=iters,
        converged=converged,
        history=history,
        cost_history=cost_history,
        method="weighted",
        cost=cost,
        info={
            "n_outliers": int(n - mask.sum()),
            "resolved_without_outliers": resolved,
            "loss": loss,
            "f_scale": f_scale,
            "outlier_threshold": outlier_threshold,
        },
    )


# --------------------------------------------------------------------------
# dispatcher
# --------------------------------------------------------------------------


def estimate(p_planned, p_actual, cov_planned=None, cov_actual=None, method: str = "weighted", **kwargs) -> EstimateResult:
    """Estimate ``T_planned_actual`` from paired points with the chosen method.

    Parameters
    ----------
    p_planned : (N, 3) array_like, mm, planned frame
    p_actual : (N, 3) array_like, mm, actual frame
    cov_planned, cov_actual : (N, 3, 3) or (3, 3) array_like, mm^2, optional
        Point covariances (see :func:`estimate_weighted`).
    method : {'weighted', 'paper', 'closed-form'}
        ``'weighted'``: :func:`estimate_weighted` (needs a covariance).
        ``'paper'``: :func:`estimate_paper_gauss_newton`; covariances are not
        used (the paper's method is unweighted).
        ``'closed-form'``: :func:`estimate_closed_form`; when covariances are
        given, each pair is weighted by ``1 / trace(cov_planned_i + cov_actual_i)``.
    **kwargs
        Passed to the chosen estimator.

    Returns
    -------
    EstimateResult
    """
    m = method.replace("_", "-").lower()
    if m == "weighted":
        if cov_planned is None and cov_actual is None:
            raise ValueError(
                "method='weighted' needs cov_planned and/or cov_actual; pass them or use method='closed-form'"
            )
        return estimate_weighted(p_planned, p_actual, cov_planned, cov_actual, **kwargs)
    if m == "paper":
        return estimate_paper_gauss_newton(p_planned, p_actual, **kwargs)
    if m in ("closed-form", "closedform"):
        if (cov_planned is not None or cov_actual is not None) and "weights" not in kwargs:
            n = len(np.asarray(p_planned))
            tr = np.zeros(n)
            for C, name in ((cov_planned, "cov_planned"), (cov_actual, "cov_actual")):
                if C is not None:
                    tr = tr + np.trace(_as_covs(C, n, name), axis1=1, axis2=2)
            if np.any(tr <= 0):
                raise ValueError("closed-form weights 1/trace(cov) need a non-zero covariance for every pair")
            kwargs["weights"] = 1.0 / tr
        return estimate_closed_form(p_planned, p_actual, **kwargs)
    raise ValueError(f"method must be 'weighted', 'paper' or 'closed-form', got {method!r}")
