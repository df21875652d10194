"""Estimators of the base displacement ``T_planned_actual`` from paired 3-D points.

Grid point ``i`` is measured twice: ``p_planned[i]`` in the planned base frame
and ``p_actual[i]`` in the actual base frame, with (paper eq 3)::

    p_planned[i] = T_planned_actual @ p_actual[i]

Estimators are objects in one registry
--------------------------------------
Every estimator is a subclass of :class:`Estimator` registered with
:func:`register` in :data:`ESTIMATORS` (``name -> instance``):

* ``"weighted"`` (:class:`~pipeline.estimation.ml.WeightedML`): the exact
  maximum likelihood under anisotropic point covariances on *both* point
  sets (the residual covariance ``S(R)`` inside the cost, its ``dS/dR`` term
  in the gradient), Levenberg-Marquardt on the left perturbation ``xi`` of
  ``docs/conventions.md`` with steps accepted on that cost, converged at its
  stationary point; robust loss, Mahalanobis outlier rejection and a
  covariance of the result.
* ``"fused"`` (:class:`~pipeline.estimation.ml.FusedML`): ``basecal run``'s
  fused estimate from both sensors' pairs: the sensors' robust fits, their
  consistency test, then the Gaussian ML on both or the fallback to one.
* ``"kalman"`` (:class:`~pipeline.estimation.ml.KalmanFused`): the Kalman
  filter of :mod:`pipeline.estimation.fusion` over the pairs in the order given.
* ``"weighted-gaussian"`` (:class:`~pipeline.estimation.ml.GaussianML`): the
  weighted estimator with a Gaussian (linear) loss and no outlier rejection.
* ``"paper"`` (:class:`~pipeline.estimation.paper.PaperGaussNewton`): the
  paper's section 3.1, exactly: Gauss-Newton on the ZYX Euler pose vector
  ``x = [p, phi, theta, psi]`` (eqs 4-6) with the damping factor ``beta``.
* ``"closed-form"`` (:class:`~pipeline.estimation.closed_form.ClosedForm`):
  Horn / Umeyama / Kabsch without scale (:func:`cameras.transforms.kabsch`),
  with the reflection fix; optional per-point scalar weights.

The unweighted two (paper, closed form) report, when the points' covariances
are given, the sandwich covariance of an unweighted fit under them
(:func:`~pipeline.estimation.normal_equations.sandwich_covariance`), honest
under anisotropic noise; without covariances the unit-weight
``sigma^2 H^-1`` (isotropic noise assumed).

This module is the public face: the classes live in
:mod:`pipeline.estimation.ml`, :mod:`~pipeline.estimation.paper` and
:mod:`~pipeline.estimation.closed_form`, the results, checks and the registry
in :mod:`pipeline.estimation.base`, and are registered here, in the order of
the accuracy sweeps' rows. :func:`estimate` (``method=NAME``), ``basecal run``
(through :func:`estimate_weighted` and :func:`estimate_paper_gauss_newton`,
thin forms of the registered objects) and the Monte-Carlo sweeps of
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
Monte-Carlo trials and returns a :class:`BatchEstimate`. Both run the same
code, a single problem being the batch of one: :func:`cameras.transforms.kabsch`
and, in :mod:`pipeline.estimation.normal_equations`, :func:`unit_weight_covariance`,
:func:`sandwich_covariance`, :func:`paper_normal_equations` and the weighted
estimator's :func:`~pipeline.estimation.ml_solver.solve_ml` (every
problem its own Levenberg-Marquardt damping, acceptance and convergence test);
the single path adds what only it needs (input checks naming the fault, a
rank test per iteration, histories). The paper's batched form runs a fixed
number of its steps (tested against the single path).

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

from pipeline.estimation.base import (
    BATCH_RANK_RTOL,
    COINCIDENT_ATOL_MM,
    COLLINEAR_RTOL,
    DEFAULT_F_SCALE,
    ESTIMATORS,
    JACOBIAN_RCOND,
    OUTLIER_THRESHOLD,
    PRACTICAL_TOL_MM,
    PRACTICAL_TOL_RAD,
    BatchEstimate,
    DegenerateGeometryError,
    EstimateResult,
    Estimator,
    check_point_pairs,
    get_estimator,
    register,
)
from pipeline.estimation.closed_form import ClosedForm
from pipeline.estimation.ml import (
    FALLBACK_RULE,
    ML_TOL_SIGMA,
    FusedML,
    GaussianML,
    KalmanFused,
    WeightedML,
    choose_fallback,
)
from pipeline.estimation.ml_solver import ml_terms
from pipeline.estimation.normal_equations import (  # noqa: F401  (the private two: for the tests)
    _paper_moments,
    _residual_cholesky,
    euler_cov_to_xi_cov,
    euler_zyx_partials,
    euler_zyx_rate_matrix,
    inverse_sym3,
    paper_normal_equations,
    paper_residual_and_jacobian,
    residual_jacobian_xi,
    sandwich_covariance,
    unit_weight_covariance,
    whitened_residuals_and_jacobian,
)
from pipeline.estimation.paper import PaperGaussNewton

__all__ = [
    "COINCIDENT_ATOL_MM",
    "COLLINEAR_RTOL",
    "JACOBIAN_RCOND",
    "OUTLIER_THRESHOLD",
    "DEFAULT_F_SCALE",
    "PRACTICAL_TOL_MM",
    "PRACTICAL_TOL_RAD",
    "ML_TOL_SIGMA",
    "BATCH_RANK_RTOL",
    "FALLBACK_RULE",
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
    "FusedML",
    "KalmanFused",
    "choose_fallback",
    "check_point_pairs",
    "euler_zyx_partials",
    "euler_zyx_rate_matrix",
    "euler_cov_to_xi_cov",
    "paper_residual_and_jacobian",
    "paper_normal_equations",
    "residual_jacobian_xi",
    "whitened_residuals_and_jacobian",
    "inverse_sym3",
    "ml_terms",
    "sandwich_covariance",
    "unit_weight_covariance",
    "estimate_paper_gauss_newton",
    "estimate_closed_form",
    "estimate_weighted",
    "estimate",
]

#: The built-in estimators in the order of their sweep rows (registered here, once).
for _cls in (WeightedML, FusedML, KalmanFused, GaussianML, PaperGaussNewton, ClosedForm):
    register(_cls)
del _cls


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
        ``xi`` by :func:`euler_cov_to_xi_cov` (isotropic noise assumed; given
        the points' covariances, ``estimate(..., method="paper")`` reports the
        sandwich under them). ``mahalanobis`` is None.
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
        ``covariance`` (no point covariances given here; with them, through
        ``estimate(..., method="closed-form")``, the sandwich under them) is
        ``sigma^2 (sum w_i J_i^T J_i)^-1`` with ``J_i`` from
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
    tol: float = ML_TOL_SIGMA,
) -> EstimateResult:
    """Maximum-likelihood ``T_planned_actual`` under anisotropic point covariances: the ``"weighted"`` estimator.

    See :class:`~pipeline.estimation.ml.WeightedML` for the method: the exact
    likelihood (the residual covariance ``S_i(R)`` a function of the rotation,
    its ``dS/dR`` term in the gradient), Levenberg-Marquardt with its steps
    accepted on that cost, to its stationary point; then one re-solve without
    the outliers.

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
        Converged when the Gauss-Newton step to the cost's stationary point is
        below ``tol`` sigmas (the Newton decrement ``sqrt(g^T H^-1 g)``; default
        :data:`~pipeline.estimation.ml.ML_TOL_SIGMA`). ``converged`` is False
        when ``max_iter`` iterations did not get there.

    Returns
    -------
    EstimateResult
        ``method='weighted'``. ``covariance = (sum_inliers J_i^T S_i^-1 J_i)^-1`` at
        the solution (the inliers' Fisher information; no residual-variance
        rescaling: the given covariances are taken as true); with a robust loss
        and pairs beyond its corner, the M-estimator's sandwich with the
        weights ``rho'`` (a little larger, and honest). ``converged``: the
        stationarity test above was met. ``mahalanobis`` holds ``d_i`` for every pair at the solution;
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
