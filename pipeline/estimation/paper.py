"""The paper's Gauss-Newton (section 3.1, eqs 4-6): the ``"paper"`` estimator.

See :func:`pipeline.estimation.estimators.estimate_paper_gauss_newton` for the
method. The estimate is the paper's; its covariance is not the paper's
unit-weight ``sigma^2 (J^T J)^-1`` when the points' covariances are given:
then it is the sandwich of :func:`pipeline.estimation.normal_equations.sandwich_covariance`
(the unweighted fit's honest covariance under anisotropic noise).
"""

from __future__ import annotations

import math

import numpy as np

from cameras.transforms import make_T
from pipeline.estimation.base import (
    JACOBIAN_RCOND,
    PRACTICAL_TOL_MM,
    PRACTICAL_TOL_RAD,
    BatchEstimate,
    DegenerateGeometryError,
    Estimator,
    EstimateResult,
    _check_euler_rank,
    check_point_pairs,
    unweighted_result,
)
from pipeline.estimation.normal_equations import (
    _as_covs,
    _paper_covariance,
    _paper_moments,
    euler_zyx_R_floats,
    paper_normal_equations,
    paper_step,
    paper_step_constants,
    sandwich_covariance,
)

__all__ = ["PaperGaussNewton", "PAPER_BATCH_ITERATIONS"]

#: Steps of eq 6 the batched form runs on every trial (fixed, so that every trial's arithmetic is
#: independent of the others in its batch; with beta = 0.75 the error contracts 4x a step).
PAPER_BATCH_ITERATIONS = 30


class PaperGaussNewton(Estimator):
    """The paper's Gauss-Newton on the ZYX Euler pose vector (section 3.1, eqs 4-6), unweighted.

    See :func:`estimate_paper_gauss_newton`. :meth:`estimate_batch` runs
    ``n_iter`` (default :data:`PAPER_BATCH_ITERATIONS`) steps of eq 6 from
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
        constants = paper_step_constants(moments)
        xs = x.tolist()  # the iteration in Python floats (numpy's per-call cost dominates a 6x6 step)
        R, trig = euler_zyx_R_floats(*xs[3:])
        iterates, rotations = [xs], [R]
        step_norms: list[float] = []
        iterations_practical = None
        converged = False
        k = 0
        for k in range(1, max_iter + 1):
            # _check_euler_rank's test on the cos and sin of theta at hand (it raises, with its words, where it fails)
            if not (abs(trig[2]) / (1.0 + abs(trig[3])) >= JACOBIAN_RCOND and math.isfinite(xs[0] + xs[1] + xs[2])):
                _check_euler_rank(xs, f"the paper's Jacobian J_f at iteration {k}", hint)
            step = paper_step(xs, R, trig, constants, beta)  # = beta * pinv(J) @ f, eq 6
            xs = [a - b for a, b in zip(xs, step)]
            R, trig = euler_zyx_R_floats(*xs[3:])
            iterates.append(xs)
            rotations.append(R)
            st2 = step[0] * step[0] + step[1] * step[1] + step[2] * step[2]
            sr2 = step[3] * step[3] + step[4] * step[4] + step[5] * step[5]
            step_norms.append(math.sqrt(st2 + sr2))
            if iterations_practical is None and math.sqrt(st2) < practical_tol_mm and \
                    math.sqrt(sr2) < practical_tol_rad:
                iterations_practical = k
            if step_norms[-1] < tol:
                converged = True
                break
        history = np.array(iterates)
        f = pp - pa @ np.swapaxes(np.array(rotations), 1, 2)  # every iterate's residual (eq 4), at once
        f -= history[:, None, :3]
        cost_history = (0.5 * np.einsum("kni,kni->k", f, f)).tolist()
        history = list(history)
        x = np.array(xs)
        if not np.all(np.isfinite(x)):
            raise DegenerateGeometryError("the paper's Gauss-Newton diverged to non-finite values; check the inputs")

        _check_euler_rank(x, "the paper's Jacobian J_f at the solution", hint)
        if cov_planned is not None or cov_actual is not None:  # the sandwich (and |f|^2 / (3N - 6) for the record)
            R = np.array(rotations[-1])
            sigma2 = 2.0 * cost_history[-1] / (3 * n - 6)
            cov = sandwich_covariance(R, x[:3], pp, pa, _covs_or_none(cov_planned, n, "cov_planned"),
                                      _covs_or_none(cov_actual, n, "cov_actual"))[0]
            kind = "sandwich"
        else:
            JtJ, _, R = paper_normal_equations(x, moments)
            cov, sigma2 = _paper_covariance(x, R, JtJ, pp, pa)
            kind = "unit-weight"
        T = make_T(R, x[:3])
        return unweighted_result(
            T, cov, pp, pa,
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
                "covariance": kind,
            },
        )

    def estimate_batch(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, beta: float = 0.75,
                       n_iter: int | None = None, tol: float = 1e-10) -> BatchEstimate:
        pp = np.asarray(p_planned, dtype=float)
        pa = np.asarray(p_actual, dtype=float)
        n_iter = PAPER_BATCH_ITERATIONS if n_iter is None else int(n_iter)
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
            if cov_planned is None and cov_actual is None:
                cov, _ = _paper_covariance(x, R, JtJ, pp, pa)
            else:
                cov = sandwich_covariance(R, x[..., :3], pp, pa, cov_planned, cov_actual)[0]
        conv = ok & (np.linalg.norm(step, axis=-1) < tol)
        return BatchEstimate(make_T(R, x[..., :3]), cov, ok, conv, self.name)




def _covs_or_none(C, n: int, name: str):
    """Validated (N, 3, 3) covariances, or None."""
    return None if C is None else _as_covs(C, n, name)
