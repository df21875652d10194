"""The estimators' common ground: results, input checks, tolerances and the registry.

:mod:`pipeline.estimation.estimators` is the public face (every name below is
importable from it); the estimators themselves live in
:mod:`pipeline.estimation.ml` (weighted maximum likelihood, the fused
estimate of ``basecal run``, the Kalman filter), :mod:`pipeline.estimation.paper`
(the paper's Gauss-Newton) and :mod:`pipeline.estimation.closed_form` (Kabsch).
Frames, units and the ``xi`` convention are documented in
:mod:`pipeline.estimation.estimators`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from cameras.transforms import R_to_euler_zyx, R_to_quat, apply_T, kabsch, make_T
from pipeline.estimation.normal_equations import _as_covs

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
    inliers : (M, N) bool or None
        The pairs in each trial's final solve (weighted estimators).
    mahalanobis2 : (M, N) float or None
        Every pair's squared Mahalanobis residual at the solution (weighted estimators).
    info : dict
        Method-specific arrays (e.g. the fused estimate's decision per trial).
    """

    T_planned_actual: np.ndarray
    covariance: np.ndarray
    ok: np.ndarray
    converged: np.ndarray
    method: str
    n_outliers: np.ndarray | None = None
    inliers: np.ndarray | None = None
    mahalanobis2: np.ndarray | None = None
    info: Mapping[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ok)


def pose_vectors(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The paper's pose vectors ``[x, y, z, phi, theta, psi]`` (mm, rad, ZYX) of (K, 3, 3) rotations and (K, 3)
    translations, for an estimator's history: the closed formulas (``R = Rz(phi) Ry(theta) Rx(psi)``), which
    are :func:`cameras.transforms.vec6_from_T`'s angles away from gimbal lock at a fraction of its cost."""
    if len(R) <= 16:  # a few (an estimate's history): Python floats
        return np.array([[*tk, math.atan2(Rk[1][0], Rk[0][0]), math.asin(min(1.0, max(-1.0, -Rk[2][0]))),
                          math.atan2(Rk[2][1], Rk[2][2])] for Rk, tk in zip(R.tolist(), t.tolist())]).reshape(-1, 6)
    ang = np.stack([np.arctan2(R[:, 1, 0], R[:, 0, 0]), np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0)),
                    np.arctan2(R[:, 2, 1], R[:, 2, 2])], axis=1)
    return np.concatenate([t, ang], axis=1)


def unweighted_result(T: np.ndarray, cov: np.ndarray, pp: np.ndarray, pa: np.ndarray, **fields) -> EstimateResult:
    """The :class:`EstimateResult` of an unweighted fit (no Mahalanobis distances): residuals from the points."""
    r = pp - apply_T(T, pa)
    return EstimateResult(T_planned_actual=T, covariance=cov, residuals_mm=r,
                          residual_norms_mm=np.linalg.norm(r, axis=1), mahalanobis=None, **fields)


# --------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------


def _as_points(p, name: str) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array of points in mm, got shape {p.shape}")
    return p


def _spread(lam, n: int) -> tuple[float, float]:
    """RMS extent and RMS distance off the best line of N points, from the eigenvalues (ascending) of
    their centred scatter matrix (the squared singular values of the centred points)."""
    l0, l1, l2 = (max(float(v), 0.0) for v in lam)
    return math.sqrt(l2 / n), math.sqrt((l0 + l1) / n)


def _cloud_degeneracy(p: np.ndarray, name: str) -> str | None:
    """Return a description of why ``p`` (N, 3) cannot fix a rotation, or None."""
    n = len(p)
    c = p - p.mean(axis=0)
    cc = c.T @ c
    extent, off_line = _spread(np.linalg.eigvalsh(cc), n)  # (eigvalsh of c^T c: cheaper than c's SVD)
    if extent < COINCIDENT_ATOL_MM:
        return (
            f"{name}: all {n} points coincide (RMS spread {extent:.3g} mm); "
            "need at least 3 non-collinear grid points spread over the workspace"
        )
    if off_line < COLLINEAR_RTOL * extent:
        return (
            f"need at least 3 non-collinear grid points; got {n} points in {name} spread "
            f"{off_line:.3g} mm (RMS) off a line {np.ptp(c @ np.linalg.eigh(cc)[1][:, 2]):.4g} mm long "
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
    both = np.stack([pp, pa])  # (2, N, 3): both sets' tests at once (one estimate's fixed cost)
    if not np.isfinite(both).all():
        for name, p in (("p_planned", pp), ("p_actual", pa)):
            bad = ~np.all(np.isfinite(p), axis=1)
            if bad.any():
                rows = np.flatnonzero(bad).tolist()
                raise DegenerateGeometryError(
                    f"{name} has NaN or infinite coordinates at rows {rows[:10]}{'...' if len(rows) > 10 else ''}; "
                    "drop those pairs from both sets before estimating"
                )
    n = len(pp)
    if n < 3:
        raise DegenerateGeometryError(
            f"need at least 3 non-collinear grid points; got {n} point pair(s)"
        )
    c = both - both.sum(axis=1, keepdims=True) / n
    spreads = [_spread(lam, n) for lam in np.linalg.eigvalsh(np.swapaxes(c, 1, 2) @ c).tolist()]
    if all(e >= COINCIDENT_ATOL_MM and o >= COLLINEAR_RTOL * e for e, o in spreads):
        return pp, pa
    for name, p in (("p_planned", pp), ("p_actual", pa)):  # which set, and why, in words
        why = _cloud_degeneracy(p, name)
        if why is not None:
            raise DegenerateGeometryError(why)
    return pp, pa


def _check_euler_rank(x, what: str, hint: str = "") -> None:
    """Raise when the paper's Jacobian ``J_f`` (eq 5) at ``x`` is rank deficient.

    ``J_f = [-I, skew(R p_i) E]`` = (the ``xi`` Jacobian, of full rank for the
    non-collinear points :func:`check_point_pairs` lets through) times
    ``diag(I, E)``, so ``J_f`` loses rank exactly where the Euler-rate matrix
    ``E`` (:func:`euler_zyx_rate_matrix`) does: its singular values are
    ``sqrt(1 +- sin theta)`` and 1, their ratio ``|cos theta| / (1 + |sin theta|)``.
    ``x``: the (6,) pose vector (an array or a list of floats).
    """
    th = float(x[4])
    ratio = abs(math.cos(th)) / (1.0 + abs(math.sin(th))) if all(map(math.isfinite, map(float, x))) else 0.0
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



#: Batched closed form: a trial whose cross-covariance has ``s2 < BATCH_RANK_RTOL s1``
#: (rank < 2) is flagged (the single path raises); ``COLLINEAR_RTOL ** 2``.
BATCH_RANK_RTOL = COLLINEAR_RTOL**2


def _check_kabsch_rank(S: np.ndarray) -> None:
    """Raise when the singular values (3,) of a Kabsch cross-covariance leave it rank < 2."""
    if S[1] < BATCH_RANK_RTOL * S[0] or S[0] <= 0:
        raise DegenerateGeometryError(
            "the weighted cross-covariance of the point sets has rank < 2 "
            f"(singular values {S.tolist()}): need at least 3 non-collinear grid points "
            "with positive weight"
        )


def _closed_form_T(pp: np.ndarray, pa: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The weighted Kabsch transform of one problem; raises when the weighted geometry has rank < 2."""
    R, t, S = kabsch(pp, pa, w)
    _check_kabsch_rank(S)
    return make_T(R, t)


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
    needs_sensors : bool
        The estimator takes ``sensors=`` (every pair's sensor, ``"camera"`` or
        ``"encoders"``): the sweeps pass it on ``"both"`` data.
    """

    name: str = ""
    description: str = ""
    sweep: tuple | None = None
    needs_sensors: bool = False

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


