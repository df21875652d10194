"""The closed form (Horn / Umeyama / Kabsch, no scale): the ``"closed-form"`` estimator.

See :func:`pipeline.estimation.estimators.estimate_closed_form`. With the
points' covariances given, the reported covariance is the sandwich of
:func:`pipeline.estimation.normal_equations.sandwich_covariance` (honest
under anisotropic noise); without, the unit-weight ``sigma^2 H^-1`` of
:func:`pipeline.estimation.normal_equations.unit_weight_covariance`.
"""

from __future__ import annotations

import numpy as np

from cameras.transforms import apply_T, kabsch, make_T, vec6_from_T
from pipeline.estimation.base import (
    BATCH_RANK_RTOL,
    BatchEstimate,
    DegenerateGeometryError,
    Estimator,
    EstimateResult,
    _check_H_rank,
    _closed_form_T,
    _covariance_traces,
    check_point_pairs,
    unweighted_result,
)
from pipeline.estimation.normal_equations import _as_covs, sandwich_covariance, unit_weight_covariance

__all__ = ["ClosedForm"]


class ClosedForm(Estimator):
    """Least-squares rigid transform in closed form (Horn / Umeyama / Kabsch, no scale).

    See :func:`pipeline.estimation.estimators.estimate_closed_form`. With
    covariances (and no ``weights``) each pair is weighted by
    ``1 / trace(cov_planned_i + cov_actual_i)`` unless
    ``weight_by_covariance=False`` (the accuracy sweeps run it unweighted), and
    the covariance is the sandwich under them.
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
        kind = "unit-weight"
        if cov_planned is not None or cov_actual is not None:
            cov = sandwich_covariance(T[:3, :3], T[:3, 3], pp, pa,
                                      None if cov_planned is None else _as_covs(cov_planned, n, "cov_planned"),
                                      None if cov_actual is None else _as_covs(cov_actual, n, "cov_actual"), w)[0]
            kind = "sandwich"
        r = pp - apply_T(T, pa)
        w_user = w if weights is None else np.asarray(weights, dtype=float)
        cost = 0.5 * float(np.einsum("n,ni,ni->", w_user, r, r))
        return unweighted_result(
            T, cov, pp, pa,
            inliers=w > 0,
            iterations=0,
            converged=True,
            history=[vec6_from_T(T)],
            cost_history=[cost],
            method="closed-form",
            cost=cost,
            info={"sigma2_mm2": float(sigma2), "covariance": kind},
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
        if cov_planned is None and cov_actual is None:
            cov = unit_weight_covariance(R, t, pp, pa, weights)[0]
        else:
            cov = sandwich_covariance(R, t, pp, pa, cov_planned, cov_actual, weights)[0]
        return BatchEstimate(make_T(R, t), cov, ok, ok.copy(), self.name)


