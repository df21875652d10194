"""Estimators of the base displacement ``T_planned_actual`` from paired 3-D points.

Grid point ``i`` is measured twice: ``p_planned[i]`` in the planned base frame
and ``p_actual[i]`` in the actual base frame, with (paper eq 3)::

    p_planned[i] = T_planned_actual @ p_actual[i]

Estimators are objects in one registry
--------------------------------------
Every estimator is a subclass of :class:`Estimator` registered with
:func:`register` in :data:`ESTIMATORS` (``name -> instance``):

* ``"weighted"`` (:class:`WeightedML`): maximum likelihood under anisotropic
  point covariances on *both* point sets, Levenberg-Marquardt on the left
  perturbation ``xi`` of ``docs/conventions.md``, robust loss, Mahalanobis
  outlier rejection and a covariance of the result.
* ``"kalman"`` (:class:`KalmanFused`): the Kalman filter of
  :mod:`pipeline.estimation.fusion` over the pairs in the order given.
* ``"weighted-gaussian"`` (:class:`GaussianML`): the weighted estimator with a
  Gaussian (linear) loss and no outlier rejection.
* ``"paper"`` (:class:`PaperGaussNewton`): the paper's section 3.1, exactly:
  Gauss-Newton on the ZYX Euler pose vector ``x = [p, phi, theta, psi]``
  (eqs 4-6) with the damping factor ``beta``.
* ``"closed-form"`` (:class:`ClosedForm`): Horn / Umeyama / Kabsch without
  scale (:func:`cameras.transforms.kabsch`), with the reflection fix;
  optional per-point scalar weights.

:func:`estimate` (``method=NAME``), ``basecal run`` (through
:func:`estimate_weighted` and :func:`estimate_paper_gauss_newton`, thin
forms of the registered objects) and the Monte-Carlo sweeps of
:mod:`synth.accuracy.montecarlo` all dispatch through the registry.

**Adding an estimator is one class**::

    @register
    class MyEstimator(Estimator):
        name = "mine"
        description = "what it is"

        def estimate(self, p_planned, p_actual, cov_planned=None, cov_actual=None, **options):
            ...
            return EstimateResult(...)

``estimate(..., method="mine")`` then finds it, and the accuracy sweeps run
it (one row, on the baseline sensor's pairs, unless ``sweep`` says otherwise:
see :attr:`Estimator.sweep`); :meth:`Estimator.estimate_batch` loops over
trials unless the class vectorises it.

One problem, or M at once
-------------------------
``estimate`` solves one problem ((N, 3) points) and returns an
:class:`EstimateResult` (residuals, history, diagnostics); ``estimate_batch``
solves M problems ((M, N, 3) points, (M, N, 3, 3) covariances) for the
Monte-Carlo trials and returns a :class:`BatchEstimate`. Both run on the same
batched core functions (:func:`cameras.transforms.kabsch` and, in
:mod:`pipeline.estimation.normal_equations`, :func:`unit_weight_covariance`,
:func:`paper_normal_equations`, :func:`weighted_normal_equations`), a single
problem being the batch of one; the single path adds what only it needs
(input checks naming the fault, a convergence test per iteration, the
Levenberg-Marquardt damping of the weighted estimator, histories), the batch
runs a fixed number of vectorised steps (tested against the single path).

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
from a rank-deficient problem (a batch flags such trials in ``ok``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from cameras.transforms import R_to_euler_zyx, R_to_quat, apply_T, check_rigid, exp_se3, kabsch, make_T, vec6_from_T
from pipeline.estimation.fusion import Measurement, kalman_fuse
from pipeline.estimation.normal_equations import (
    _LOSSES,
    _apply_step,
    _as_covs,
    _paper_covariance,
    _paper_f_J,
    _paper_moments,
    _residual_cholesky,
    _rho,
    _sym,
    euler_cov_to_xi_cov,
    euler_zyx_partials,
    euler_zyx_rate_matrix,
    inverse_sym3,
    paper_normal_equations,
    paper_residual_and_jacobian,
    residual_jacobian_xi,
    unit_weight_covariance,
    weighted_normal_equations,
    whitened_residuals_and_jacobian,
)

__all__ = [
    "COINCIDENT_ATOL_MM",
    "COLLINEAR_RTOL",
    "JACOBIAN_RCOND",
    "OUTLIER_THRESHOLD",
    "DEFAULT_F_SCALE",
    "PRACTICAL_TOL_MM",
    "PRACTICAL_TOL_RAD",
    "BATCH_ITERATIONS",
    "EstimateResult",
    "BatchEstimate",
    "DegenerateGeometryError",
    "Estimator",
    "ESTIMATORS",
    "register",
    "get_estimator",
    "ClosedForm",
    "PaperGaussNewton",
    "WeightedML",
    "GaussianML",
    "KalmanFused",
    "check_point_pairs",
    "euler_zyx_partials",
    "euler_zyx_rate_matrix",
    "euler_cov_to_xi_cov",
    "paper_residual_and_jacobian",
    "paper_normal_equations",
    "residual_jacobian_xi",
    "whitened_residuals_and_jacobian",
    "inverse_sym3",
    "unit_weight_covariance",
    "weighted_normal_equations",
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


@dataclass(frozen=True, eq=False)
class BatchEstimate:
    """Results of M estimations at once (:meth:`Estimator.estimate_batch`, e.g. Monte-Carlo trials).

    Attributes
    ----------
    T_planned_actual : (M, 4, 4) float
    covariance : (M, 6, 6) float
        Covariance of ``xi`` (the module docstring's convention), as the
        single estimate reports it.
    ok : (M,) bool
        False where a trial has no usable estimate (degenerate geometry, too
        few inliers, non-finite numbers): the single estimate would raise.
    converged : (M,) bool
        The method's stopping test was met (always ``ok`` for the closed form).
    method : str
        The estimator's name.
    n_outliers : (M,) int or None
        Pairs left out as outliers (weighted estimators).
    """

    T_planned_actual: np.ndarray
    covariance: np.ndarray
    ok: np.ndarray
    converged: np.ndarray
    method: str
    n_outliers: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.ok)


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


def _check_euler_rank(x: np.ndarray, what: str, hint: str = "") -> None:
    """Raise when the paper's Jacobian ``J_f`` (eq 5) at ``x`` is rank deficient.

    ``J_f = [-I, skew(R p_i) E]`` = (the ``xi`` Jacobian, of full rank for the
    non-collinear points :func:`check_point_pairs` lets through) times
    ``diag(I, E)``, so ``J_f`` loses rank exactly where the Euler-rate matrix
    ``E`` (:func:`euler_zyx_rate_matrix`) does: its singular values are
    ``sqrt(1 +- sin theta)`` and 1, their ratio ``|cos theta| / (1 + |sin theta|)``.
    """
    ratio = abs(float(np.cos(x[4]))) / (1.0 + abs(float(np.sin(x[4])))) if np.all(np.isfinite(x)) else 0.0
    if not ratio >= JACOBIAN_RCOND:
        raise DegenerateGeometryError(
            f"{what} is rank deficient (Euler-rate singular-value ratio {ratio:.3g} < {JACOBIAN_RCOND:g}): "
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



#: Iterations of the batched estimators (fixed, so that every trial's
#: arithmetic is independent of the others in its batch): the weighted ML's
#: Gauss-Newton steps before the outlier test (``weighted``) and after it
#: (``resolve``), and the paper's damped Gauss-Newton steps (``paper``).
BATCH_ITERATIONS = {"weighted": 3, "resolve": 3, "paper": 30}
#: Batched weighted ML: trials go on iterating (robust loss: IRLS converges
#: linearly) while their step exceeds this (mm and rad together, as the single
#: path's ``tol``), up to ``GN_MAX_ITER`` steps; converged where it fell below.
GN_TOL = 1e-9
GN_MAX_ITER = 30
#: IRLS steps (robust far from the solution) before Newton's Huber curvature is used.
NEWTON_AFTER = 2
#: Batched closed form: a trial whose cross-covariance has ``s2 < BATCH_RANK_RTOL s1``
#: (rank < 2) is flagged (the single path raises); ``COLLINEAR_RTOL ** 2``.
BATCH_RANK_RTOL = COLLINEAR_RTOL**2
# --------------------------------------------------------------------------
# the registry
# --------------------------------------------------------------------------


class Estimator:
    """An estimator of ``T_planned_actual`` from paired points: subclass, set ``name``, implement :meth:`estimate`.

    Attributes
    ----------
    name : str
        The registry key and ``method=`` of :func:`estimate`.
    description : str
        One line, for listings and reports.
    sweep : tuple of (row, data, label, options) or None
        The rows this estimator contributes to the accuracy sweeps
        (:mod:`synth.accuracy.montecarlo`): the row's name, the data it runs on
        (``"camera"``, ``"encoders"``, ``"both"`` (both sensors' pairs, in
        arrival order), ``"per_point"`` (one pair a point, both sensors'
        information-weighted mean) or ``"baseline"`` (the sweep's baseline
        sensor)), a label and options for :meth:`estimate_batch` /
        :meth:`estimate`. None (the default): one row named ``name`` on the
        baseline data; ``()``: none.
    """

    name: str = ""
    description: str = ""
    sweep: tuple | None = None

    def estimate(self, p_planned, p_actual, cov_planned=None, cov_actual=None, **options) -> EstimateResult:
        """One problem: (N, 3) points (mm), optional (N, 3, 3) / (3, 3) covariances (mm^2)."""
        raise NotImplementedError

    def estimate_batch(self, p_planned, p_actual, cov_planned=None, cov_actual=None, **options) -> BatchEstimate:
        """M problems: (M, N, 3) points, optional (M, N, 3, 3) covariances.

        This default solves them one at a time with :meth:`estimate`; a trial
        that raises ``ValueError`` is ``ok = False``. Subclasses vectorise it.
        """
        pp = np.asarray(p_planned, dtype=float)
        M = len(pp)
        T = np.full((M, 4, 4), np.nan)
        cov = np.full((M, 6, 6), np.nan)
        ok = np.zeros(M, dtype=bool)
        conv = np.zeros(M, dtype=bool)
        for m in range(M):
            try:
                r = self.estimate(pp[m], p_actual[m], None if cov_planned is None else cov_planned[m],
                                  None if cov_actual is None else cov_actual[m], **options)
            except (ValueError, np.linalg.LinAlgError):
                continue
            T[m], cov[m], ok[m], conv[m] = r.T_planned_actual, r.covariance, True, r.converged
        return BatchEstimate(T, cov, ok, conv, self.name)

    def sweep_rows(self) -> tuple:
        """The accuracy-sweep rows (see :attr:`sweep`), defaults filled in."""
        if self.sweep is None:
            return ((self.name, "baseline", self.description or self.name, {}),)
        return tuple(self.sweep)

    def __repr__(self) -> str:
        return f"<estimator {self.name!r}: {self.description}>"


#: The registered estimators, ``name -> instance``, in registration order.
ESTIMATORS: dict[str, Estimator] = {}

#: Other spellings :func:`get_estimator` accepts.
_ALIASES = {"closedform": "closed-form"}


def register(cls: type) -> type:
    """Class decorator: add an instance of ``cls`` (an :class:`Estimator` with a ``name``) to :data:`ESTIMATORS`."""
    inst = cls()
    if not isinstance(inst, Estimator) or not inst.name:
        raise ValueError(f"{cls.__name__} must be an Estimator subclass with a name")
    old = ESTIMATORS.get(inst.name)
    if old is not None and type(old) is not cls:
        raise ValueError(f"an estimator named {inst.name!r} is already registered ({type(old).__name__})")
    ESTIMATORS[inst.name] = inst
    return cls


def get_estimator(name: str) -> Estimator:
    """The registered estimator called ``name`` (case and ``_`` / ``-`` do not matter).

    Raises
    ------
    ValueError
        Unknown name; the message lists the registered ones.
    """
    key = str(name).replace("_", "-").lower()
    key = _ALIASES.get(key, key)
    if key not in ESTIMATORS:
        raise ValueError(f"method must be one of {list(ESTIMATORS)}, got {name!r}")
    return ESTIMATORS[key]


def _needs_covariances(name: str, cov_planned, cov_actual) -> None:
    if cov_planned is None and cov_actual is None:
        raise ValueError(
            f"the {name!r} estimator needs cov_planned and/or cov_actual; without covariances use "
            "method='closed-form' (estimate_closed_form)"
        )


def _covariance_traces(cov_planned, cov_actual, n: int) -> np.ndarray:
    """``trace(cov_planned_i) + trace(cov_actual_i)`` (a rotation-invariant scalar variance), (N,)."""
    tr = np.zeros(n)
    for C, name in ((cov_planned, "cov_planned"), (cov_actual, "cov_actual")):
        if C is not None:
            tr = tr + np.trace(_as_covs(C, n, name), axis1=1, axis2=2)
    return tr


# --------------------------------------------------------------------------
# weighted maximum likelihood (anisotropic covariances on both sets)
# --------------------------------------------------------------------------


@register
class WeightedML(Estimator):
    """Maximum-likelihood ``T_planned_actual`` under anisotropic point covariances (robust by default).

    Both point sets are noisy: ``r_i = p_planned_i - T p_actual_i`` has
    covariance ``S_i = cov_planned_i + R cov_actual_i R^T``, re-evaluated with
    the current ``R``. With ``W_i = S_i^-1`` and ``d_i^2 = r_i^T W_i r_i`` (the
    squared Mahalanobis distance) the robust cost
    ``0.5 f_scale^2 sum_i rho(d_i^2 / f_scale^2)`` is minimised over the left
    perturbation ``xi`` (``T <- exp_se3(delta) @ T``) with the analytic
    Jacobian of :func:`residual_jacobian_xi` (normal equations
    :func:`weighted_normal_equations`, IRLS weights ``rho'``). The start is the
    closed form weighted by ``1 / trace(S_i)`` (trace is rotation invariant).
    Then pairs with ``d_i > outlier_threshold`` are flagged, excluded and the
    problem is re-solved once from the current estimate.

    :meth:`estimate` runs Levenberg-Marquardt to a step below ``tol``;
    :meth:`estimate_batch` runs Gauss-Newton (IRLS, with Newton's Huber
    curvature once near the solution) for :data:`BATCH_ITERATIONS` steps and on
    while a trial's step exceeds :data:`GN_TOL`, on the same normal equations.
    """

    name = "weighted"
    description = "weighted maximum likelihood, robust (Huber) with Mahalanobis outlier rejection"
    sweep = (("camera", "camera", "camera only (weighted ML)", {}),
             ("encoders", "encoders", "encoders only (weighted ML)", {}))
    #: Robust-loss options and their defaults.
    defaults = {"loss": "huber", "f_scale": DEFAULT_F_SCALE, "outlier_threshold": OUTLIER_THRESHOLD}

    def _robust(self, options: Mapping[str, Any]) -> tuple[str, float, float | None]:
        unknown = sorted(set(options) - set(self.defaults))
        if unknown:
            raise TypeError(f"{self.name} estimator: unknown option(s) {unknown}; expected {sorted(self.defaults)}")
        o = {**self.defaults, **options}
        loss, f_scale, thr = o["loss"], o["f_scale"], o["outlier_threshold"]
        if loss not in _LOSSES:
            raise ValueError(f"loss must be one of {_LOSSES}, got {loss!r}")
        f_scale = DEFAULT_F_SCALE if f_scale is None else float(f_scale)
        if not f_scale > 0:
            raise ValueError(f"f_scale must be > 0, got {f_scale}")
        return loss, f_scale, thr

    # -- one problem ------------------------------------------------------------
    def estimate(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, T0=None, max_iter: int = 50,
                 tol: float = 1e-10, **robust) -> EstimateResult:
        """One problem; see :func:`estimate_weighted` for the parameters and the result."""
        pp, pa = check_point_pairs(p_planned, p_actual)
        n = len(pp)
        loss, f_scale, outlier_threshold = self._robust(robust)
        _needs_covariances(self.name, cov_planned, cov_actual)
        Cp = _as_covs(cov_planned, n, "cov_planned")
        Ca = _as_covs(cov_actual, n, "cov_actual")
        tr = np.trace(Cp, axis1=1, axis2=2) + np.trace(Ca, axis1=1, axis2=2)
        if np.any(tr <= 0):
            raise ValueError(
                f"pairs {np.flatnonzero(tr <= 0)[:10].tolist()} have zero covariance in both sets; "
                "give every pair a positive definite covariance"
            )
        T = _closed_form_T(pp, pa, (1.0 / tr) / (1.0 / tr).max()) if T0 is None else check_rigid(T0, "T0")
        _residual_cholesky(T[:3, :3], Cp, Ca)  # every S_i positive definite, or say which is not
        f2 = f_scale**2
        problem = (pp[None], pa[None], Cp[None], Ca[None])

        def evaluate(T, mask):
            """(cost, H, g, d2) at T over the pairs in ``mask``."""
            H, g, d2 = weighted_normal_equations(*problem, T[None, :3, :3], T[None, :3, 3], mask[None] * 1.0,
                                                 loss, f2)
            d2 = d2[0]
            if not np.all(np.isfinite(d2)) or np.any(d2 < 0):
                _residual_cholesky(T[:3, :3], Cp, Ca)
                raise ValueError("the weighted estimator's residual covariances became singular; check them")
            return 0.5 * f2 * float(_rho(d2[mask] / f2, loss)[0].sum()), H[0], g[0], d2

        mask = np.ones(n, dtype=bool)
        history = [vec6_from_T(T)]
        cost_history = [evaluate(T, mask)[0]]
        T, iters, converged, cost = _lm(evaluate, T, mask, max_iter, tol, history, cost_history)
        d2 = evaluate(T, mask)[3]
        resolved = False
        if outlier_threshold is not None and np.any(d2 > outlier_threshold**2):
            mask = d2 <= outlier_threshold**2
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
            T, it2, converged, cost = _lm(evaluate, T, mask, max_iter, tol, history, cost_history)
            iters += it2
            resolved = True
            d2 = evaluate(T, mask)[3]
        H = weighted_normal_equations(*problem, T[None, :3, :3], T[None, :3, 3], mask[None] * 1.0)[0][0]
        _check_H_rank(H, "the weighted estimator's final")
        cov = _sym(np.linalg.inv(H))
        r = pp - apply_T(T, pa)
        return EstimateResult(
            T_planned_actual=T,
            covariance=cov,
            residuals_mm=r,
            residual_norms_mm=np.linalg.norm(r, axis=1),
            mahalanobis=np.sqrt(d2),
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
                "estimator": self.name,
            },
        )

    # -- M problems ---------------------------------------------------------------
    def estimate_batch(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, n_iter: int | None = None,
                       resolve_iter: int | None = None, **robust) -> BatchEstimate:
        """M problems at once: (M, N, 3) points, (M, N, 3, 3) covariances (both given, zeros allowed).

        ``n_iter`` Gauss-Newton steps (default ``BATCH_ITERATIONS["weighted"]``),
        on while a step exceeds :data:`GN_TOL`; then, where some pair's
        Mahalanobis distance exceeds ``outlier_threshold``, ``resolve_iter`` more
        (default ``BATCH_ITERATIONS["resolve"]``) without those pairs. The
        covariance is the inverse of the un-robustified normal matrix of the
        inliers at the solution, as in :meth:`estimate`.
        """
        loss, f_scale, thr = self._robust(robust)
        n_iter = BATCH_ITERATIONS["weighted"] if n_iter is None else int(n_iter)
        resolve_iter = BATCH_ITERATIONS["resolve"] if resolve_iter is None else int(resolve_iter)
        pp = np.asarray(p_planned, dtype=float)
        pa = np.asarray(p_actual, dtype=float)
        _needs_covariances(self.name, cov_planned, cov_actual)
        cp = np.zeros(pp.shape + (3,)) if cov_planned is None else np.asarray(cov_planned, dtype=float)
        ca = np.zeros(pp.shape + (3,)) if cov_actual is None else np.asarray(cov_actual, dtype=float)
        f2 = f_scale**2
        M, N = pp.shape[:2]
        tr = np.trace(cp, axis1=2, axis2=3) + np.trace(ca, axis1=2, axis2=3)
        R, t, s = kabsch(pp, pa, 1.0 / tr)
        ok = (s[:, 1] >= BATCH_RANK_RTOL * s[:, 0]) & (s[:, 0] > 0)
        mask = np.ones((M, N))
        R, t, conv = _gauss_newton(pp, pa, cp, ca, R, t, mask, loss, f2, n_iter)
        n_out = np.zeros(M, int)
        H, _, d2 = weighted_normal_equations(pp, pa, cp, ca, R, t, mask)
        if thr is not None:
            out = d2 > thr**2
            redo = np.flatnonzero(out.any(axis=1))
            if len(redo):
                m2 = (~out[redo]).astype(float)
                n_out[redo] = out[redo].sum(1)
                ok[redo] &= m2.sum(1) >= 3
                args = (pp[redo], pa[redo], cp[redo], ca[redo])
                R2, t2, c2 = _gauss_newton(*args, R[redo], t[redo], m2, loss, f2, resolve_iter)
                R[redo], t[redo], conv[redo] = R2, t2, c2
                H[redo] = weighted_normal_equations(*args, R2, t2, m2)[0]
        with np.errstate(all="ignore"):
            cov = _sym(np.linalg.inv(H))
        ok &= np.all(np.isfinite(cov), axis=(1, 2)) & np.all(np.isfinite(t), axis=1)
        return BatchEstimate(make_T(R, t), cov, ok, conv & ok, self.name, n_out)


def _lm(evaluate, T, mask, max_iter, tol, history, cost_history):
    """Levenberg-Marquardt / IRLS on ``xi`` over the pairs in ``mask``. Returns (T, iterations, converged, cost).

    Steps from the IRLS normal equations ``(H + lam diag(H)) delta = -g``,
    accepted where they do not raise the robust cost; converged when a step
    is below ``tol`` (or the damping saturates).
    """
    cost, H, g, _ = evaluate(T, mask)
    lam = 1e-4
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        _check_H_rank(H, f"the weighted estimator's (iteration {it})")
        Hd = np.diag(np.diag(H))
        while True:
            delta = -np.linalg.solve(H + lam * Hd, g)
            small = np.linalg.norm(delta) < tol
            T_new = exp_se3(delta) @ T
            new = evaluate(T_new, mask)
            if new[0] <= cost or small:
                if new[0] <= cost:
                    T = T_new
                    cost, H, g, _ = new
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


def _gauss_newton(pp, pa, cp, ca, R, t, mask, loss, f2, n_iter, tol=GN_TOL, max_iter=GN_MAX_ITER):
    """``n_iter`` Gauss-Newton (IRLS) steps for every trial, then more, up to ``max_iter``, for
    the trials whose last step (mm and rad together) is still above ``tol``.

    Returns (R, t, converged (M,) bool: the last step was at most ``tol``).
    """
    R, t = R.copy(), t.copy()
    active = np.arange(len(R))
    for it in range(max_iter):
        if it >= n_iter and len(active) == 0:
            break
        newton = it >= NEWTON_AFTER
        if len(active) == len(R):
            H, g, _ = weighted_normal_equations(pp, pa, cp, ca, R, t, mask, loss, f2, newton)
        else:
            H, g, _ = weighted_normal_equations(pp[active], pa[active], cp[active], ca[active], R[active],
                                                t[active], mask[active], loss, f2, newton)
        with np.errstate(all="ignore"):
            delta = -np.linalg.solve(H, g[..., None])[..., 0]
        R[active], t[active] = _apply_step(R[active], t[active], delta)
        if it + 1 >= n_iter:
            big = ~(np.linalg.norm(delta, axis=1) <= tol)
            active = active[big]
    converged = np.ones(len(R), dtype=bool)
    converged[active] = False
    return R, t, converged


@register
class KalmanFused(Estimator):
    """The Kalman filter of :mod:`pipeline.estimation.fusion` over the pairs, in the order given.

    :meth:`estimate` feeds every pair to :func:`pipeline.estimation.fusion.kalman_fuse`
    as one measurement (``sensors`` and ``points`` label them; options such
    as ``gate`` go to the filter). Its final estimate minimises the batch
    Mahalanobis cost of all the pairs it fused (see the fusion module), so
    :meth:`estimate_batch`, for the Monte-Carlo trials, is that batch solve:
    the Gaussian weighted ML (:class:`GaussianML`) on all pairs. The filter
    folds its first measurements with weights at an intermediate rotation;
    the two agree to ~0.002 sigma on the median draw (tested).
    """

    name = "kalman"
    description = "Kalman filter over both sensors' pairs in arrival order"
    sweep = (("fused", "both", "fused (Kalman)", {}),)

    def estimate(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, sensors=None, points=None,
                 **fuse_options) -> EstimateResult:
        pp, pa = check_point_pairs(p_planned, p_actual)
        n = len(pp)
        _needs_covariances(self.name, cov_planned, cov_actual)
        _as_covs(cov_planned, n, "cov_planned")  # validated; the filter takes them as given
        _as_covs(cov_actual, n, "cov_actual")
        Cp = np.broadcast_to(np.zeros((3, 3)) if cov_planned is None else np.asarray(cov_planned, float), (n, 3, 3))
        Ca = np.broadcast_to(np.zeros((3, 3)) if cov_actual is None else np.asarray(cov_actual, float), (n, 3, 3))
        ms = [Measurement(pp[k], pa[k], Cp[k], Ca[k], "pair" if sensors is None else str(sensors[k]),
                          k if points is None else int(points[k])) for k in range(n)]
        res = kalman_fuse(ms, **fuse_options)
        T = res.T_planned_actual
        r = pp - apply_T(T, pa)
        d2 = np.einsum("ni,nij,nj->n", r, inverse_sym3(Cp + T[:3, :3] @ Ca @ T[:3, :3].T), r)
        inliers = np.array([not st.gated for st in res.steps])
        cost = 0.5 * float(d2[inliers].sum())
        return EstimateResult(
            T_planned_actual=T, covariance=res.covariance, residuals_mm=r, residual_norms_mm=np.linalg.norm(r, axis=1),
            mahalanobis=np.sqrt(d2), inliers=inliers, iterations=int(sum(st.iterations for st in res.steps)),
            converged=True, history=[vec6_from_T(T)], cost_history=[cost], method=self.name, cost=cost,
            info={"fusion": res, "n_outliers": int(n - inliers.sum())},
        )

    def estimate_batch(self, p_planned, p_actual, cov_planned=None, cov_actual=None, **options) -> BatchEstimate:
        res = GAUSSIAN_ML.estimate_batch(p_planned, p_actual, cov_planned, cov_actual, **options)
        return BatchEstimate(res.T_planned_actual, res.covariance, res.ok, res.converged, self.name, res.n_outliers)


@register
class GaussianML(WeightedML):
    """The weighted maximum likelihood with a Gaussian (linear) loss and no outlier rejection.

    The exact Gaussian ML when the noise is Gaussian by construction (the
    accuracy sweeps, where every pair is an inlier).
    """

    name = "weighted-gaussian"
    description = "weighted maximum likelihood, Gaussian loss, no outlier rejection"
    sweep = (("weighted", "per_point", "weighted ML, both sensors fused per point", {}),)
    defaults = {"loss": "linear", "f_scale": DEFAULT_F_SCALE, "outlier_threshold": None}


GAUSSIAN_ML = ESTIMATORS["weighted-gaussian"]


# --------------------------------------------------------------------------
# the paper's Gauss-Newton (section 3.1, eqs 4-6)
# --------------------------------------------------------------------------


@register
class PaperGaussNewton(Estimator):
    """The paper's Gauss-Newton on the ZYX Euler pose vector (section 3.1, eqs 4-6), unweighted.

    See :func:`estimate_paper_gauss_newton`. :meth:`estimate_batch` runs
    ``n_iter`` (default ``BATCH_ITERATIONS["paper"]``) steps of eq 6 from
    ``x = 0`` on every trial, on the same normal equations
    (:func:`paper_normal_equations`).
    """

    name = "paper"
    description = "the paper's Gauss-Newton (eqs 4-6), unweighted"
    sweep = (("paper", "baseline", "paper's Gauss-Newton (eqs 4-6)", {}),)

    def estimate(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, beta: float = 0.75, x0=None,
                 tol: float = 1e-10, max_iter: int = 100, practical_tol_mm: float = PRACTICAL_TOL_MM,
                 practical_tol_rad: float = PRACTICAL_TOL_RAD) -> EstimateResult:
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
        moments = _paper_moments(pp, pa)
        partials = euler_zyx_partials(x[3:])
        f = _paper_f_J(x, pp, pa, partials, jacobian=False)[0]
        history = [x.copy()]
        cost_history = [0.5 * float(f @ f)]
        step_norms: list[float] = []
        iterations_practical = None
        converged = False
        k = 0
        for k in range(1, max_iter + 1):
            _check_euler_rank(x, f"the paper's Jacobian J_f at iteration {k}", hint)
            JtJ, Jtf, _ = paper_normal_equations(x, moments, partials)
            step = beta * np.linalg.solve(JtJ, Jtf)  # = beta * pinv(J) @ f, eq 6
            x = x - step
            partials = euler_zyx_partials(x[3:])
            f = _paper_f_J(x, pp, pa, partials, jacobian=False)[0]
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

        _check_euler_rank(x, "the paper's Jacobian J_f at the solution", hint)
        JtJ, _, R = paper_normal_equations(x, moments, partials)
        cov, sigma2 = _paper_covariance(x, R, JtJ, pp, pa)
        T = make_T(R, x[:3])
        r = pp - apply_T(T, pa)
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
                "sigma2_mm2": float(sigma2),
                "beta": beta,
            },
        )

    def estimate_batch(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, beta: float = 0.75,
                       n_iter: int | None = None, tol: float = 1e-10) -> BatchEstimate:
        pp = np.asarray(p_planned, dtype=float)
        pa = np.asarray(p_actual, dtype=float)
        n_iter = BATCH_ITERATIONS["paper"] if n_iter is None else int(n_iter)
        moments = _paper_moments(pp, pa)
        x = np.zeros(pp.shape[:-2] + (6,))
        step = np.full_like(x, np.inf)
        with np.errstate(all="ignore"):
            for _ in range(n_iter):
                JtJ, Jtf, _ = paper_normal_equations(x, moments)
                step = beta * np.linalg.solve(JtJ, Jtf[..., None])[..., 0]
                x = x - step
            ok = np.all(np.isfinite(x), axis=-1)
            JtJ, _, R = paper_normal_equations(x, moments)
            cov, _ = _paper_covariance(x, R, JtJ, pp, pa)
        conv = ok & (np.linalg.norm(step, axis=-1) < tol)
        return BatchEstimate(make_T(R, x[..., :3]), cov, ok, conv, self.name)


# --------------------------------------------------------------------------
# closed form (Horn / Umeyama / Kabsch, no scale)
# --------------------------------------------------------------------------


def _closed_form_T(pp: np.ndarray, pa: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The weighted Kabsch transform of one problem; raises when the weighted geometry has rank < 2."""
    R, t, S = kabsch(pp, pa, w)
    if S[1] < BATCH_RANK_RTOL * S[0] or S[0] <= 0:
        raise DegenerateGeometryError(
            "the weighted cross-covariance of the point sets has rank < 2 "
            f"(singular values {S.tolist()}): need at least 3 non-collinear grid points "
            "with positive weight"
        )
    return make_T(R, t)


@register
class ClosedForm(Estimator):
    """Least-squares rigid transform in closed form (Horn / Umeyama / Kabsch, no scale).

    See :func:`estimate_closed_form`. With covariances (and no ``weights``)
    each pair is weighted by ``1 / trace(cov_planned_i + cov_actual_i)`` unless
    ``weight_by_covariance=False``; the accuracy sweeps run it unweighted.
    """

    name = "closed-form"
    description = "closed form (Kabsch / Umeyama), optional scalar weights"
    sweep = (("closed_form", "baseline", "closed form, unweighted (Kabsch)", {"weight_by_covariance": False}),)

    def _weights(self, cov_planned, cov_actual, n: int, weights, weight_by_covariance: bool):
        if weights is not None or not weight_by_covariance or (cov_planned is None and cov_actual is None):
            return weights
        tr = _covariance_traces(cov_planned, cov_actual, n)
        if np.any(tr <= 0):
            raise ValueError("closed-form weights 1/trace(cov) need a non-zero covariance for every pair")
        return 1.0 / tr

    def estimate(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, weights=None,
                 weight_by_covariance: bool = True) -> EstimateResult:
        pp, pa = check_point_pairs(p_planned, p_actual)
        n = len(pp)
        weights = self._weights(cov_planned, cov_actual, n, weights, weight_by_covariance)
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
        T = _closed_form_T(pp, pa, w)
        cov, sigma2, H = unit_weight_covariance(T[:3, :3], T[:3, 3], pp, pa, w)
        _check_H_rank(H, "the closed-form")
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
            info={"sigma2_mm2": float(sigma2)},
        )

    def estimate_batch(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, weights=None,
                       weight_by_covariance: bool = True) -> BatchEstimate:
        pp = np.asarray(p_planned, dtype=float)
        pa = np.asarray(p_actual, dtype=float)
        if weights is None and weight_by_covariance and (cov_planned is not None or cov_actual is not None):
            tr = sum(np.trace(np.asarray(C, dtype=float), axis1=-2, axis2=-1)
                     for C in (cov_planned, cov_actual) if C is not None)
            weights = 1.0 / tr
        R, t, s = kabsch(pp, pa, weights)
        ok = (s[..., 1] >= BATCH_RANK_RTOL * s[..., 0]) & (s[..., 0] > 0)
        cov = unit_weight_covariance(R, t, pp, pa, weights)[0]
        return BatchEstimate(make_T(R, t), cov, ok, ok.copy(), self.name)


# --------------------------------------------------------------------------
# the functions of one problem (thin forms of the registered estimators)
# --------------------------------------------------------------------------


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
    """The paper's Gauss-Newton estimate of ``T_planned_actual`` (section 3.1): the ``"paper"`` estimator.

    Unknown ``x = [p_bb1, Phi_bb1] = [x, y, z, phi, theta, psi]`` (eq 2, mm and
    ZYX Euler angles in rad, ``R = Rz(phi) Ry(theta) Rx(psi)``); residual ``f``
    eq 4; Jacobian eq 5 (analytic, :func:`paper_residual_and_jacobian`);
    update eq 6::

        x(k+1) = x(k) - beta * pinv(J_f(k)) @ f(k)

    with ``pinv(J_f) f = (J_f^T J_f)^-1 J_f^T f`` from the normal equations
    (:func:`paper_normal_equations`). Because the update is a damped
    Gauss-Newton step, the error contracts by about ``1 - beta`` per iteration
    (0.25 for the paper's 0.75) near the solution: convergence is linear, not
    quadratic, unless ``beta = 1``.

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
    return ESTIMATORS["paper"].estimate(p_planned, p_actual, beta=beta, x0=x0, tol=tol, max_iter=max_iter,
                                        practical_tol_mm=practical_tol_mm, practical_tol_rad=practical_tol_rad)


def estimate_closed_form(p_planned, p_actual, weights=None) -> EstimateResult:
    """Least-squares rigid transform in closed form (Horn / Umeyama / Kabsch, no scale): the ``"closed-form"`` estimator.

    Minimises ``sum_i w_i |p_planned_i - R p_actual_i - t|^2`` exactly
    (:func:`cameras.transforms.kabsch`): with weighted centroids ``c_p``, ``c_a``
    and ``H = sum w_i (a_i - c_a)(p_i - c_p)^T = U S V^T``,
    ``R = V diag(1, 1, det(V U^T)) U^T`` (the reflection fix) and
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
        ``sigma^2 = sum w_i |r_i|^2 / (3N - 6)`` (N counting positive weights;
        :func:`unit_weight_covariance`). ``mahalanobis`` is None; ``inliers``
        marks the positive weights.

    Raises
    ------
    DegenerateGeometryError
        See :func:`check_point_pairs`; also fewer than 3 positive weights or a
        rank-deficient weighted geometry.
    ValueError
        Weights of the wrong shape, negative or non-finite.
    """
    return ESTIMATORS["closed-form"].estimate(p_planned, p_actual, weights=weights)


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
    """Maximum-likelihood ``T_planned_actual`` under anisotropic point covariances: the ``"weighted"`` estimator.

    See :class:`WeightedML` for the method. Levenberg-Marquardt (IRLS weights
    ``rho'``) to a step below ``tol``, then one re-solve without the outliers.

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
        ``method='weighted'``. ``covariance = (sum_inliers J_i^T S_i^-1 J_i)^-1`` at
        the solution, from the un-robustified normal matrix of the inliers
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
    return ESTIMATORS["weighted"].estimate(p_planned, p_actual, cov_planned, cov_actual, T0=T0, loss=loss,
                                           f_scale=f_scale, outlier_threshold=outlier_threshold, max_iter=max_iter,
                                           tol=tol)


def estimate(p_planned, p_actual, cov_planned=None, cov_actual=None, method: str = "weighted", **kwargs) -> EstimateResult:
    """Estimate ``T_planned_actual`` from paired points with a registered estimator.

    Parameters
    ----------
    p_planned : (N, 3) array_like, mm, planned frame
    p_actual : (N, 3) array_like, mm, actual frame
    cov_planned, cov_actual : (N, 3, 3) or (3, 3) array_like, mm^2, optional
        Point covariances (see :func:`estimate_weighted`).
    method : str
        A name in :data:`ESTIMATORS`: ``'weighted'`` (:func:`estimate_weighted`,
        needs a covariance), ``'weighted-gaussian'``, ``'kalman'``, ``'paper'``
        (:func:`estimate_paper_gauss_newton`; covariances are not used, the
        paper's method is unweighted), ``'closed-form'``
        (:func:`estimate_closed_form`; when covariances are given, each pair is
        weighted by ``1 / trace(cov_planned_i + cov_actual_i)``), or any
        estimator registered since.
    **kwargs
        Passed to the estimator's ``estimate``.

    Returns
    -------
    EstimateResult
    """
    return get_estimator(method).estimate(p_planned, p_actual, cov_planned, cov_actual, **kwargs)
