"""The weighted maximum likelihood, and the fused estimate of ``basecal run``.

Registered (by :mod:`pipeline.estimation.estimators`):

* ``"weighted"`` (:class:`WeightedML`): the exact maximum likelihood under
  anisotropic covariances on both point sets, robust (Huber) with a
  Mahalanobis outlier test: the estimate of each sensor in ``basecal run``.
* ``"fused"`` (:class:`FusedML`): what ``basecal run`` reports as the fused
  estimate: each sensor's robust fit, the camera-vs-encoders consistency test
  (:mod:`pipeline.estimation.consistency`), then the Gaussian maximum
  likelihood over both sensors' pairs less the pairs the single fits flagged,
  or, when the sensors disagree, the fallback to one sensor with its
  covariance inflated by the disagreement (:func:`choose_fallback`).
* ``"kalman"`` (:class:`KalmanFused`): the Kalman filter of
  :mod:`pipeline.estimation.fusion` over the pairs in the order given.
* ``"weighted-gaussian"`` (:class:`GaussianML`): the weighted estimator with
  the Gaussian loss and no outlier test.

One implementation for one problem and for M
--------------------------------------------
:meth:`WeightedML.estimate` is the batch of one of :meth:`WeightedML.estimate_batch`:
both run :func:`_weighted_ml`, i.e. :func:`pipeline.estimation.ml_solver.solve_ml`
(Levenberg-Marquardt with every problem's own damping, steps and acceptance
on the exact cost, converged at its stationary point); the single form adds
the input checks that name the fault, the rank test per iteration and the
history.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from cameras.transforms import apply_T, check_rigid, invert_T, kabsch, log_se3, make_T, skew, vec6_from_T
from pipeline.estimation.base import (
    BATCH_RANK_RTOL,
    DEFAULT_F_SCALE,
    OUTLIER_THRESHOLD,
    BatchEstimate,
    DegenerateGeometryError,
    Estimator,
    EstimateResult,
    _check_H_rank,
    _check_kabsch_rank,
    pose_vectors,
    _needs_covariances,
    check_point_pairs,
)
from pipeline.estimation.consistency import CONSISTENCY_LEVEL, _chi2_ppf, disagreement, residual_p_value
from pipeline.estimation.fusion import Measurement, kalman_fuse, measurement_arrays
from pipeline.estimation.ml_solver import ML_BLOCK_ELEMENTS, MLProblem, ml_covariance, solve_ml
from pipeline.estimation.normal_equations import (
    _LOSSES,
    _as_covs,
    _residual_cholesky,
    _sym,
    inverse_sym3,
)

__all__ = ["WeightedML", "GaussianML", "FusedML", "KalmanFused", "ML_TOL_SIGMA", "ML_MAX_ITER", "ML_BLOCK_ELEMENTS",
           "SENSOR_ORDER", "FALLBACK_RULE", "choose_fallback"]

#: The weighted ML has converged when its Gauss-Newton step to the cost's stationary point is below this
#: many sigmas (the Newton decrement ``sqrt(g^T H^-1 g)``, ``H`` ~ the Fisher information).
ML_TOL_SIGMA = 1e-5
#: Levenberg-Marquardt iterations per solve (before and after the outlier test).
ML_MAX_ITER = 50

#: The sensors, in the order one frame's measurements arrive.
SENSOR_ORDER = ("camera", "encoders")

#: When the sensors disagree, which one the fused estimate falls back to.
FALLBACK_RULE = ("the sensor whose own residuals are consistent with its stated noise; when both or neither "
                 "are, the more precise one (smaller translation covariance)")


# --------------------------------------------------------------------------
# the weighted maximum likelihood: one implementation, M problems
# --------------------------------------------------------------------------


def _blocks(M: int, N: int):
    """Slices of trials of about :data:`ML_BLOCK_ELEMENTS` points x trials."""
    step = max(1, ML_BLOCK_ELEMENTS // max(N, 1))
    return [slice(a, min(a + step, M)) for a in range(0, M, step)]


def _weighted_ml(pp, pa, cp, ca, R, t, ok, loss: str, f2: float, threshold, max_iter: int, tol: float, *, mask=None,
                 on_iteration=None, check=None, validate_inliers=None, symmetric: bool = False) -> dict:
    """Solve M problems from ``(R, t)``: LM on every pair, the outlier test, LM again without the outliers.

    In blocks of trials (:func:`_blocks`); the trials whose outlier test
    flags a pair are re-solved together, whatever block they came from.
    Returns a dict of ``R, t, cov, info, ok, converged, iterations, cost, d2 (N, M), mask (N, M), n_out,
    resolved``. ``validate_inliers(mask (N,))`` (one problem) may raise before the re-solve.
    ``symmetric``: the covariances are symmetric already (:class:`MLProblem`).
    """
    M, N = pp.shape[:2]
    mask = np.ones((N, M)) if mask is None else np.ascontiguousarray(np.asarray(mask, dtype=float).T)
    R, t, ok = np.array(R, dtype=float), np.array(t, dtype=float), np.array(ok, dtype=bool)
    conv, iters, cost = np.zeros(M, dtype=bool), np.zeros(M, dtype=int), np.zeros(M)
    d2, H = np.zeros((N, M)), np.zeros((M, 6, 6))
    opts = dict(max_iter=max_iter, tol=tol, on_iteration=on_iteration, check=check)
    blocks = _blocks(M, N)
    probs = []

    def solve(b, prob, m):
        out = solve_ml(prob, R[b], t[b], m, loss, f2, active=ok[b], **opts)
        R[b], t[b], conv[b], it, cost[b], d2[:, b], H[b], ok[b] = out
        iters[b] += it

    for b in blocks:
        probs.append(MLProblem(pp[b], pa[b], cp[b], ca[b], symmetric=symmetric))
        solve(b, probs[-1], mask[:, b])
    n_out = np.zeros(M, dtype=int)
    resolved = np.zeros(M, dtype=bool)
    if threshold is not None:
        out = (d2 > threshold**2) & (mask > 0)
        redo = np.flatnonzero(out.any(axis=0) & ok)
        if len(redo):
            mask[:, redo] *= ~out[:, redo]
            if validate_inliers is not None:
                validate_inliers(mask[:, 0] > 0)
            ok[redo] &= mask[:, redo].sum(axis=0) >= 3
            n_out[redo] = out[:, redo].sum(axis=0)
            resolved[redo] = True
            for b in _blocks(len(redo), N):
                k = redo[b]
                solve(k, MLProblem(pp[k], pa[k], cp[k], ca[k], symmetric=symmetric), mask[:, k])
    # the covariance: for the Gaussian loss the inverse of the solver's own matrix (the Fisher information
    # of the inliers at the solution); for a robust one the M-estimator's sandwich at the solution
    if loss == "linear":
        info = H
        with np.errstate(all="ignore"):
            cov = _sym(np.linalg.inv(info))
    else:
        cov = np.concatenate([ml_covariance(prob, R[b], t[b], mask[:, b], loss, f2) for b, prob in zip(blocks, probs)])
        with np.errstate(all="ignore"):
            info = np.linalg.inv(cov)
    ok &= np.all(np.isfinite(cov), axis=(1, 2)) & np.all(np.isfinite(t), axis=1)
    return {"R": R, "t": t, "cov": cov, "info": info, "ok": ok, "converged": conv & ok, "iterations": iters,
            "cost": cost, "d2": d2, "mask": mask > 0, "n_out": n_out, "resolved": resolved}


class WeightedML(Estimator):
    """The exact maximum likelihood of ``T_planned_actual`` under anisotropic covariances on both point sets.

    Both point sets are noisy: ``r_i = p_planned_i - T p_actual_i`` has
    covariance ``S_i(R) = cov_planned_i + R cov_actual_i R^T``. With the true
    points eliminated, the negative log likelihood is ``0.5 sum d_i^2``,
    ``d_i^2 = r_i^T S_i(R)^-1 r_i``, with ``S`` a function of the rotation
    (what ``scipy.optimize.least_squares`` minimises given the whitened residual
    with ``S(R)`` inside); the robust cost is ``0.5 f^2 sum rho(d_i^2 / f^2)``
    (scipy's losses on the squared Mahalanobis distance). It is minimised over
    the left perturbation ``xi`` (``T <- exp_se3(delta) @ T``) by
    Levenberg-Marquardt: gradient with the ``dS/dR`` term, Gauss-Newton matrix
    ``sum rho' J^T S^-1 J`` (with the Huber loss's Newton curvature where few
    pairs are in its linear zone), steps accepted where the same cost does not
    rise, converged when the step to the stationary point is below
    :data:`ML_TOL_SIGMA` sigmas (:func:`pipeline.estimation.ml_solver.ml_terms`,
    :func:`~pipeline.estimation.ml_solver.solve_ml`). The start is the
    closed form weighted by ``1 / trace(S_i)`` (trace is rotation invariant).
    Then pairs with ``d_i > outlier_threshold`` are flagged, excluded and the
    problem is re-solved once from the current estimate. The covariance is the
    inverse Fisher information of the inliers at the solution,
    ``(sum J^T S^-1 J)^-1``, with a robust loss the M-estimator's sandwich
    with its weights ``rho'`` (:func:`~pipeline.estimation.ml_solver.ml_covariance`:
    the same where no pair is beyond the Huber corner, a little larger, and
    honest, where some are).

    The frozen-``S`` equations (``sum J^T S^-1 r = 0``) that this estimator
    solved before drop the ``dS/dR`` term, whose mean is
    ``grad(0.5 log det S)``: a bias of ``F^-1`` times that, 0.2 sigma at 500
    camera-against-camera pairs (issue 14); the exact cost's root is unbiased
    (``tests/test_ml.py``).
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
    def estimate(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, T0=None,
                 max_iter: int = ML_MAX_ITER, tol: float = ML_TOL_SIGMA, **robust) -> EstimateResult:
        """One problem (the batch of one); see :func:`pipeline.estimation.estimators.estimate_weighted`."""
        pp, pa = check_point_pairs(p_planned, p_actual)
        n = len(pp)
        loss, f_scale, outlier_threshold = self._robust(robust)
        _needs_covariances(self.name, cov_planned, cov_actual)
        Cp = _as_covs(cov_planned, n, "cov_planned")
        Ca = _as_covs(cov_actual, n, "cov_actual")
        tr = np.einsum("nii->n", Cp) + np.einsum("nii->n", Ca)
        if np.any(tr <= 0):
            raise ValueError(
                f"pairs {np.flatnonzero(tr <= 0)[:10].tolist()} have zero covariance in both sets; "
                "give every pair a positive definite covariance"
            )
        if T0 is None:  # the batch's start, to the bit
            R0, t0, sv = kabsch(pp[None], pa[None], (1.0 / tr)[None])
            _check_kabsch_rank(sv[0])
            T = make_T(R0[0], t0[0])
        else:
            T = check_rigid(T0, "T0")
        f2 = f_scale**2  # (an S_i not positive definite stops the solve at its start, and is named below)
        poses: list = []  # (R, t) of every iterate; the pose vectors once at the end (one conversion)
        cost_history: list = []

        def on_iteration(R, t, cost):
            poses.append((R[0].copy(), t[0].copy()))
            cost_history.append(float(cost[0]))

        def check(H, it):  # the geometry's rank, once (the final matrix is tested again below)
            if it == 1:
                _check_H_rank(H[0], f"the weighted estimator's (iteration {it})")

        def validate_inliers(keep):
            n_in = int(keep.sum())
            if n_in < 3:
                raise DegenerateGeometryError(
                    f"{n - n_in} of {n} pairs exceed the Mahalanobis outlier threshold {outlier_threshold:.3g}; "
                    "fewer than 3 inliers remain: check the covariances (too small?) or the point pairing"
                )
            try:
                check_point_pairs(pp[keep], pa[keep])
            except DegenerateGeometryError as exc:
                raise DegenerateGeometryError(
                    f"after rejecting {n - n_in} outlier pair(s) the inliers are degenerate: {exc}"
                ) from None

        out = _weighted_ml(pp[None], pa[None], Cp[None], Ca[None], T[None, :3, :3], T[None, :3, 3],
                           np.ones(1, dtype=bool), loss, f2, outlier_threshold, max_iter, tol,
                           on_iteration=on_iteration, check=check, validate_inliers=validate_inliers,
                           symmetric=True)  # (_as_covs symmetrised them)
        if not out["ok"][0]:
            _residual_cholesky(out["R"][0], Cp, Ca)
            raise ValueError("the weighted estimator's residual covariances became singular; check them")
        mask = out["mask"][:, 0]
        _check_H_rank(out["info"][0], "the weighted estimator's final")
        T = make_T(out["R"][0], out["t"][0])
        history = list(pose_vectors(np.array([p[0] for p in poses]), np.array([p[1] for p in poses])))
        r = pp - apply_T(T, pa)
        return EstimateResult(
            T_planned_actual=T,
            covariance=out["cov"][0],
            residuals_mm=r,
            residual_norms_mm=np.linalg.norm(r, axis=1),
            mahalanobis=np.sqrt(out["d2"][:, 0]),
            inliers=mask,
            iterations=int(out["iterations"][0]),
            converged=bool(out["converged"][0]),
            history=history,
            cost_history=cost_history,
            method="weighted",
            cost=float(out["cost"][0]),
            info={
                "n_outliers": int(n - mask.sum()),
                "resolved_without_outliers": bool(out["resolved"][0]),
                "loss": loss,
                "f_scale": f_scale,
                "outlier_threshold": outlier_threshold,
                "estimator": self.name,
                "tol_sigma": tol,
            },
        )

    # -- M problems ---------------------------------------------------------------
    def estimate_batch(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, T0=None, mask=None,
                       max_iter: int = ML_MAX_ITER, tol: float = ML_TOL_SIGMA, **robust) -> BatchEstimate:
        """M problems at once: (M, N, 3) points, (M, N, 3, 3) covariances (zeros allowed on one side).

        The same solver as :meth:`estimate` on every trial (solved in blocks of
        about :data:`ML_BLOCK_ELEMENTS` points x trials). ``T0`` (M, 4, 4): the
        starts (default: the ``1 / trace(S)``-weighted closed form); ``mask``
        (M, N) bool: the pairs to use (default all).
        """
        loss, f_scale, thr = self._robust(robust)
        pp = np.asarray(p_planned, dtype=float)
        pa = np.asarray(p_actual, dtype=float)
        _needs_covariances(self.name, cov_planned, cov_actual)
        cp = np.zeros(pp.shape + (3,)) if cov_planned is None else np.asarray(cov_planned, dtype=float)
        ca = np.zeros(pp.shape + (3,)) if cov_actual is None else np.asarray(cov_actual, dtype=float)
        cp = np.broadcast_to(cp, pp.shape + (3,))
        ca = np.broadcast_to(ca, pp.shape + (3,))
        M, N = pp.shape[:2]
        keep = np.ones((M, N), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if T0 is None:
            tr = np.einsum("mnii->mn", cp) + np.einsum("mnii->mn", ca)
            with np.errstate(all="ignore"):
                R, t, s = kabsch(pp, pa, np.where(keep, 1.0 / tr, 0.0))
            ok = (s[:, 1] >= BATCH_RANK_RTOL * s[:, 0]) & (s[:, 0] > 0)
        else:
            T0 = np.asarray(T0, dtype=float)
            R, t = T0[:, :3, :3].copy(), T0[:, :3, 3].copy()
            ok = np.ones(M, dtype=bool)
        ok &= np.all(np.isfinite(R), axis=(1, 2)) & np.all(np.isfinite(t), axis=1) & (keep.sum(1) >= 3)
        cat = _weighted_ml(pp, pa, cp, ca, R, t, ok, loss, f_scale**2, thr, max_iter, tol,
                           mask=None if mask is None else keep)
        return BatchEstimate(make_T(cat["R"], cat["t"]), cat["cov"], cat["ok"], cat["converged"], self.name,
                             cat["n_out"], inliers=cat["mask"].T.copy(), mahalanobis2=cat["d2"].T.copy(),
                             info={"iterations": cat["iterations"], "cost": cat["cost"]})


class GaussianML(WeightedML):
    """The weighted maximum likelihood with a Gaussian (linear) loss and no outlier rejection.

    The exact Gaussian ML when the noise is Gaussian by construction (the
    accuracy sweeps, where every pair is an inlier).
    """

    name = "weighted-gaussian"
    description = "weighted maximum likelihood, Gaussian loss, no outlier rejection"
    sweep = (("weighted", "per_point", "weighted ML, both sensors fused per point", {}),)
    defaults = {"loss": "linear", "f_scale": DEFAULT_F_SCALE, "outlier_threshold": None}


WEIGHTED = WeightedML()
GAUSSIAN = GaussianML()


# --------------------------------------------------------------------------
# the fused estimate of basecal run
# --------------------------------------------------------------------------


def choose_fallback(residual_ok: Mapping[str, Any], T: Mapping[str, np.ndarray], cov: Mapping[str, np.ndarray]):
    """The sensor to trust when the two disagree (:data:`FALLBACK_RULE`), its estimate and inflated covariance.

    Parameters
    ----------
    residual_ok : {"camera": bool or (M,) bool, "encoders": ...}
        Each sensor's own residuals consistent with its stated noise
        (:func:`pipeline.estimation.consistency.residual_p_value` at
        ``1 - CONSISTENCY_LEVEL``).
    T : {"camera": (4, 4) or (M, 4, 4), "encoders": ...}
    cov : {"camera": (6, 6) or (M, 6, 6), "encoders": ...}
        Covariances of ``xi``.

    Returns
    -------
    chosen : str or (M,) str array
    T_planned_actual : (4, 4) or (M, 4, 4)
    covariance : (6, 6) or (M, 6, 6)
        The chosen estimate's, plus ``d d^T`` with ``d`` the other estimate as
        a perturbation of it (the disagreement).
    """
    c, e = SENSOR_ORDER
    Tc, Te = np.asarray(T[c], float), np.asarray(T[e], float)

    def precision(Ts, C):  # trace of the estimate's translation covariance
        G = np.concatenate([np.broadcast_to(np.eye(3), Ts.shape[:-2] + (3, 3)), -skew(Ts[..., :3, 3])], axis=-1)
        return np.trace(G @ np.asarray(C, float) @ np.swapaxes(G, -1, -2), axis1=-2, axis2=-1)

    ok_c, ok_e = np.asarray(residual_ok[c], bool), np.asarray(residual_ok[e], bool)
    camera = np.where(ok_c != ok_e, ok_c, precision(Tc, cov[c]) <= precision(Te, cov[e]))
    cam = camera[..., None, None]
    T_ch, T_other = np.where(cam, Tc, Te), np.where(cam, Te, Tc)
    C_ch = np.where(cam, np.asarray(cov[c], float), np.asarray(cov[e], float))
    d = log_se3(T_other @ invert_T(T_ch))
    chosen = np.where(camera, c, e)
    return (str(chosen) if chosen.ndim == 0 else chosen), T_ch, C_ch + d[..., :, None] * d[..., None, :]


class FusedML(Estimator):
    """The fused estimate exactly as ``basecal run`` decides it, from both sensors' pairs.

    1. Each sensor's own robust estimate (:class:`WeightedML`, its defaults).
    2. Their consistency (:func:`pipeline.estimation.consistency.disagreement`,
       6 DoF, both covariances): consistent when the squared Mahalanobis
       distance is within the :data:`~pipeline.estimation.consistency.CONSISTENCY_LEVEL`
       quantile of chi-square(6).
    3. Consistent (or one sensor only): the Gaussian maximum likelihood
       (:class:`GaussianML`) over both sensors' pairs as independent
       measurements, less the pairs the single fits flagged as outliers (the
       Kalman filter's objective in one batch). Inconsistent: the fallback of
       :func:`choose_fallback`.

    :func:`pipeline.estimation.stages.fuse_sensors` runs the same steps on a
    dataset's pairs (with the Kalman filter's online record and its end point
    as the start). ``sensors`` names every pair's sensor (``"camera"`` or
    ``"encoders"``).
    """

    name = "fused"
    description = "basecal run's fused estimate: both sensors' robust fits, their consistency test, then the " \
                  "Gaussian ML on both sensors' pairs or the fallback to one"
    sweep = (("fused", "both", "fused (basecal run: consistency test, then fused ML or fallback)", {}),)
    needs_sensors = True

    def _split(self, sensors, n: int) -> dict:
        if sensors is None:
            raise ValueError("the fused estimator needs sensors=: the sensor ('camera' or 'encoders') of every pair")
        labels = np.asarray(sensors).astype(str)
        if labels.shape != (n,):
            raise ValueError(f"sensors must name the sensor of each of the {n} pairs, got shape {labels.shape}")
        unknown = sorted(set(labels.tolist()) - set(SENSOR_ORDER))
        if unknown:
            raise ValueError(f"sensors must be 'camera' or 'encoders', got {unknown}")
        return {s: np.flatnonzero(labels == s) for s in SENSOR_ORDER if np.any(labels == s)}

    def estimate(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, sensors=None,
                 T0=None) -> EstimateResult:
        pp, pa = check_point_pairs(p_planned, p_actual)
        n = len(pp)
        _needs_covariances(self.name, cov_planned, cov_actual)
        Cp, Ca = _as_covs(cov_planned, n, "cov_planned"), _as_covs(cov_actual, n, "cov_actual")
        idx = self._split(sensors, n)
        single = {}
        for s, k in idx.items():
            try:
                single[s] = WEIGHTED.estimate(pp[k], pa[k], Cp[k], Ca[k])
            except ValueError:  # as in basecal run: a sensor without an estimate does not take part
                pass
        keep = np.ones(n, dtype=bool)
        for s, res in single.items():
            keep[idx[s]] = res.inliers
        decision = _decide({s: (r.T_planned_actual, r.covariance, np.sum(r.mahalanobis[r.inliers] ** 2),
                                int(r.inliers.sum())) for s, r in single.items()})
        if decision["consistent"]:
            res = GAUSSIAN.estimate(pp[keep], pa[keep], Cp[keep], Ca[keep], T0=T0)
            T, C, conv, iters = res.T_planned_actual, res.covariance, res.converged, res.iterations
        else:
            T, C = decision["T"], decision["cov"]
            conv, iters = single[decision["fallback"]].converged, single[decision["fallback"]].iterations
        r = pp - apply_T(T, pa)
        d2 = np.einsum("ni,nij,nj->n", r, inverse_sym3(Cp + T[:3, :3] @ Ca @ T[:3, :3].T), r)
        cost = 0.5 * float(d2[keep].sum())
        return EstimateResult(
            T_planned_actual=T, covariance=C, residuals_mm=r, residual_norms_mm=np.linalg.norm(r, axis=1),
            mahalanobis=np.sqrt(d2), inliers=keep, iterations=iters, converged=conv,
            history=[vec6_from_T(T)], cost_history=[cost], method=self.name, cost=cost,
            info={"single": single, "consistent": decision["consistent"], "mahalanobis2": decision["m2"],
                  "fallback_sensor": decision["fallback"], "n_outliers": int(n - keep.sum())},
        )

    def estimate_batch(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, sensors=None,
                       T0=None) -> BatchEstimate:
        pp = np.asarray(p_planned, dtype=float)
        pa = np.asarray(p_actual, dtype=float)
        _needs_covariances(self.name, cov_planned, cov_actual)
        M, n = pp.shape[:2]
        cp = np.broadcast_to(np.zeros((3, 3)) if cov_planned is None else np.asarray(cov_planned, float), (M, n, 3, 3))
        ca = np.broadcast_to(np.zeros((3, 3)) if cov_actual is None else np.asarray(cov_actual, float), (M, n, 3, 3))
        idx = self._split(sensors, n)
        single = {s: WEIGHTED.estimate_batch(pp[:, k], pa[:, k], cp[:, k], ca[:, k]) for s, k in idx.items()}
        keep = np.ones((M, n), dtype=bool)
        for s, res in single.items():
            keep[:, idx[s]] = np.where(res.ok[:, None], res.inliers, True)
        stats = {s: (r.T_planned_actual, r.covariance, np.sum(np.where(r.inliers, r.mahalanobis2, 0.0), axis=1),
                     r.inliers.sum(axis=1), r.ok) for s, r in single.items()}
        decision = _decide(stats)
        fused = GAUSSIAN.estimate_batch(pp, pa, cp, ca, mask=keep, T0=T0)
        T, C = fused.T_planned_actual.copy(), fused.covariance.copy()
        ok, conv = fused.ok.copy(), fused.converged.copy()
        fb = ~decision["consistent"]
        if fb.any():
            T[fb], C[fb] = decision["T"][fb], decision["cov"][fb]
            for s in idx:
                k = fb & (decision["fallback"] == s)
                ok[k], conv[k] = single[s].ok[k], single[s].converged[k]
        n_out = n - keep.sum(axis=1)
        return BatchEstimate(T, C, ok, conv, self.name, n_out, inliers=keep,
                             info={"consistent": decision["consistent"], "mahalanobis2": decision["m2"],
                                   "fallback_sensor": decision["fallback"]})


def _decide(stats: Mapping[str, tuple]) -> dict:
    """The consistency test and the fallback from each sensor's ``(T, cov, sum of inlier d^2, n inliers[, ok])``
    (one problem, or M at once): ``consistent``, ``m2``, ``fallback`` (the sensor, or None), ``T``, ``cov``."""
    c, e = SENSOR_ORDER
    if c not in stats or e not in stats:
        return {"consistent": True if not stats or np.ndim(next(iter(stats.values()))[2]) == 0 else
                np.ones(np.shape(next(iter(stats.values()))[2]), dtype=bool), "m2": np.nan, "fallback": None,
                "T": None, "cov": None}
    (Tc, Cc, sc, nc, *okc), (Te, Ce, se, ne, *oke) = stats[c], stats[e]
    with np.errstate(all="ignore"):
        _, _, m2 = disagreement(Tc, Cc, Te, Ce)
    consistent = ~(np.asarray(m2) > _chi2_ppf(CONSISTENCY_LEVEL, 6))
    if okc:  # a batch: a trial where a sensor has no estimate fuses what there is, as basecal run does
        consistent = consistent | ~okc[0] | ~oke[0]
    resid = {c: residual_p_value(sc, nc) >= 1.0 - CONSISTENCY_LEVEL, e: residual_p_value(se, ne) >= 1.0 - CONSISTENCY_LEVEL}
    chosen, T, C = choose_fallback(resid, {c: Tc, e: Te}, {c: Cc, e: Ce})
    if np.ndim(consistent) == 0:
        consistent = bool(consistent)
        return {"consistent": consistent, "m2": float(m2), "fallback": None if consistent else chosen, "T": T, "cov": C}
    return {"consistent": consistent, "m2": m2, "fallback": np.where(consistent, "", chosen), "T": T, "cov": C}


# --------------------------------------------------------------------------
# the Kalman filter as an estimator
# --------------------------------------------------------------------------


class KalmanFused(Estimator):
    """The Kalman filter of :mod:`pipeline.estimation.fusion` over the pairs, in the order given.

    :meth:`estimate` feeds every pair to :func:`pipeline.estimation.fusion.kalman_fuse`
    as one measurement (``sensors`` and ``points`` label them; options such
    as ``gate`` go to the filter). Its final estimate minimises the batch
    Mahalanobis cost of all the pairs it fused (see the fusion module), so
    :meth:`estimate_batch`, for many trials, is that batch solve: the Gaussian
    weighted ML (:class:`GaussianML`) on all pairs. The accuracy sweeps score
    ``basecal run``'s fused estimate (:class:`FusedML`), not this one.
    """

    name = "kalman"
    description = "Kalman filter over both sensors' pairs in arrival order"
    sweep = ()

    def estimate(self, p_planned, p_actual, cov_planned=None, cov_actual=None, *, sensors=None, points=None,
                 **fuse_options) -> EstimateResult:
        pp, pa = check_point_pairs(p_planned, p_actual)
        n = len(pp)
        _needs_covariances(self.name, cov_planned, cov_actual)
        _as_covs(cov_planned, n, "cov_planned")  # validated; the filter takes them as given
        _as_covs(cov_actual, n, "cov_actual")
        Cp = np.broadcast_to(np.zeros((3, 3)) if cov_planned is None else np.asarray(cov_planned, float), (n, 3, 3))
        Ca = np.broadcast_to(np.zeros((3, 3)) if cov_actual is None else np.asarray(cov_actual, float), (n, 3, 3))
        table = measurement_arrays(*(np.array(a, dtype=float) for a in (pp, pa, Cp, Ca)))  # copies: the caller's
        # arrays may change after the call, the result's measurements do not
        ms = [Measurement.from_arrays(table, k, "pair" if sensors is None else str(sensors[k]),
                                    k if points is None else int(points[k])) for k in range(n)]
        res = kalman_fuse(ms, **fuse_options)
        T = res.T_planned_actual
        r = pp - apply_T(T, pa)
        d2 = np.einsum("ni,nij,nj->n", r, inverse_sym3(Cp + T[:3, :3] @ Ca @ T[:3, :3].T), r)
        inliers = ~res.steps.gated
        cost = 0.5 * float(d2[inliers].sum())
        return EstimateResult(
            T_planned_actual=T, covariance=res.covariance, residuals_mm=r, residual_norms_mm=np.linalg.norm(r, axis=1),
            mahalanobis=np.sqrt(d2), inliers=inliers, iterations=int(res.steps.iterations.sum()),
            converged=True, history=[vec6_from_T(T)], cost_history=[cost], method=self.name, cost=cost,
            info={"fusion": res, "n_outliers": int(n - inliers.sum())},
        )

    def estimate_batch(self, p_planned, p_actual, cov_planned=None, cov_actual=None, **options) -> BatchEstimate:
        res = GAUSSIAN.estimate_batch(p_planned, p_actual, cov_planned, cov_actual, **options)
        return BatchEstimate(res.T_planned_actual, res.covariance, res.ok, res.converged, self.name, res.n_outliers)
