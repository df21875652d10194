"""The weighted maximum likelihood's batched solver: its exact cost, gradient and matrix, and Levenberg-Marquardt.

What :class:`pipeline.estimation.ml.WeightedML` (and the Gaussian and fused
estimators on it) solves with, one problem being the batch of one: the exact
Gaussian cost of the points' residuals under ``S(R) = cp + R ca R^T``, its
gradient (with the ``dS/dR`` term) and Gauss-Newton matrix, :func:`ml_terms`
(:class:`MLProblem` holds a batch's points and covariances); the
Levenberg-Marquardt that every problem of a batch runs on them,
:func:`solve_ml`; the covariance at the estimate, :func:`ml_covariance`.

Evaluation: the terms of many problems come from one compiled pass over each
trial's points (:mod:`pipeline.estimation.compiled`, numba's JIT). Few
problems (at most :data:`ML_SMALL_ELEMENTS` points x trials) and any single
problem (the estimates of ``basecal run``) use the same pass compiled ahead
of time (:mod:`pipeline.estimation.ml_aot`, built by ``make install``; it
does not load the compiler), or where that is not built a matrix form on
(M, N, ...) arrays (:func:`_ml_terms_small`, plain numpy). The three give the
same numbers to rounding (tested).

Part of :mod:`pipeline.estimation.normal_equations` until it was split by idea;
it takes the residual algebra it shares (``_sym``, the robust losses ``_rho``,
the pose update ``_apply_step``) from there. No file I/O.
"""

from __future__ import annotations

import numpy as np

from pipeline.estimation.ml_aot import aot_kernel, as_kernel_array, run_terms
from pipeline.estimation.normal_equations import _apply_step, _rho, _sym

__all__ = [
    "MLProblem",
    "ml_terms",
    "ml_covariance",
    "solve_ml",
]

#: Levenberg-Marquardt: the damping of a first rejected step (every problem starts undamped, at
#: Gauss-Newton's step; a rejected step multiplies the damping by 10, an accepted one divides it by 10,
#: down to 0 below ``LM_LAMBDA_MIN``) and the damping at which a problem gives up.
LM_LAMBDA0 = 1e-4
LM_LAMBDA_MIN = 1e-9
LM_LAMBDA_MAX = 1e12
#: Problems of at most this many points x trials, and any single problem, are evaluated in the matrix form
#: (:class:`MLProblem`).
ML_SMALL_ELEMENTS = 2048
#: The matrix form sums the terms of a problem with more points than this over blocks of this many points:
#: the temporaries are then those of a block (~1 KiB a pair).
ML_POINT_BLOCK = 2048
#: Points x trials of a block of problems: the batched estimators solve in blocks of about
#: this size (each block's problems iterate until every one of them has converged).
ML_BLOCK_ELEMENTS = 16_000


class MLProblem:
    """M problems of paired points, built once per solve, as (M, N, ...) arrays, and how their terms are
    evaluated: the compiled pass (numba's JIT) for many; for few (at most :data:`ML_SMALL_ELEMENTS`
    points x trials) and for one problem of any size (``basecal run``'s, which then never loads the
    compiler: numba's import and code take ~0.6 s and ~60 MiB), the same pass compiled ahead of time
    where ``make install`` built it (:func:`pipeline.estimation.ml_aot.aot_kernel`), else the matrix
    form in numpy.

    Parameters
    ----------
    pp, pa : (M, N, 3) float, mm
    cp, ca : (M, N, 3, 3) float, mm^2
    small : bool, optional
        Few problems (not the JIT's pass); default by size.
    symmetric : bool, optional
        ``cp`` and ``ca`` are symmetric already (validated ones): the matrix form takes them as given
        (otherwise it symmetrises a copy; the compiled passes symmetrise as they read).
    aot : bool, optional
        Few problems: evaluated by the ahead-of-time kernel (True: it must be built; False: the matrix
        form; default: the kernel where it is built).
    """

    __slots__ = ("pp", "pa", "cp", "ca", "small", "kernel")

    def __init__(self, pp, pa, cp, ca, *, small: bool | None = None, symmetric: bool = False,
                 aot: bool | None = None):
        M, N = np.shape(pp)[:2]
        self.small = (M * N <= ML_SMALL_ELEMENTS or M == 1) if small is None else bool(small)
        self.kernel = None
        if self.small and aot is not False:
            self.kernel = aot_kernel()
            if self.kernel is None and aot:
                raise RuntimeError("the ML terms' ahead-of-time kernel is not built from this source: run "
                                   "'make install' (python -m pipeline.estimation.compiled)")
        if self.small and self.kernel is None:
            self.pp, self.pa = np.asarray(pp, dtype=float), np.asarray(pa, dtype=float)
            self.cp, self.ca = (np.asarray(C, dtype=float) if symmetric else _sym(np.asarray(C, dtype=float))
                                for C in (cp, ca))
        else:  # as the compiled passes take them, once here rather than at every evaluation
            self.pp, self.pa, self.cp, self.ca = (as_kernel_array(a) for a in (pp, pa, cp, ca))

    @property
    def shape(self) -> tuple[int, int]:
        """``(M, N)``."""
        return self.pp.shape[:2]

    def points(self, sl: slice) -> "MLProblem":
        """Every problem's points ``sl`` alone (views; the matrix form's)."""
        out = object.__new__(MLProblem)
        out.small, out.kernel = self.small, self.kernel
        out.pp, out.pa, out.cp, out.ca = (a[:, sl] for a in (self.pp, self.pa, self.cp, self.ca))
        return out

    def take(self, idx) -> "MLProblem":
        """The problems ``idx`` (an index array) alone."""
        out = object.__new__(MLProblem)
        out.small, out.kernel = self.small, self.kernel
        out.pp, out.pa, out.cp, out.ca = (a[idx] for a in (self.pp, self.pa, self.cp, self.ca))
        return out


def ml_terms(prob: MLProblem, R: np.ndarray, t: np.ndarray, mask: np.ndarray, loss: str = "linear", f2: float = 1.0,
             *, exact: bool = True, newton: bool = False, hessian: bool = True, sandwich: bool = False):
    """The (robust) maximum-likelihood cost of M problems at ``(R, t)``, its gradient and a Gauss-Newton matrix.

    The cost of a problem is ``0.5 f2 sum_n mask_n rho(d_n^2 / f2)`` with the
    squared Mahalanobis distance ``d_n^2 = r_n^T S_n(R)^-1 r_n`` of the residual
    ``r_n = pp_n - R pa_n - t`` and its covariance ``S_n(R) = cp_n + R ca_n R^T``
    *at this R* (for ``loss="linear"``, ``0.5 sum d^2``: the negative log
    likelihood with the true points eliminated, up to a constant). Its exact
    gradient w.r.t. the left perturbation ``xi`` (``T <- exp_se3(xi) @ T``),
    with ``u = S^-1 r`` and the IRLS weight ``w = mask rho'``::

        g_rho   = -sum w u
        g_omega =  sum w (u x q + u x (R ca R^T) u)          q = R pa + t

    where the last term is ``dS/dR`` (``exact``; without it, the frozen-``S``
    equations of iteratively re-weighted least squares, whose root is biased
    by ``F^-1 grad(0.5 log det S)`` when both sets are anisotropic). ``H`` is
    ``sum w J^T S^-1 J`` (Gauss-Newton, ``J`` of :func:`residual_jacobian_xi`);
    with ``newton`` the Huber loss's curvature along the residual is removed
    for the pairs in its linear zone (trials with at most a third of them
    there), so that the step is Newton's near the solution.

    Parameters
    ----------
    prob : MLProblem
    R : (M, 3, 3), t : (M, 3)
    mask : (N, M) float
        1 for the pairs in the cost, 0 for the others.
    loss : {"linear", "huber", "cauchy"}
    f2 : float
        The loss scale squared (Mahalanobis units).

    Returns
    -------
    cost : (M,) float
    g : (M, 6) float
    H : (M, 6, 6) float or None
        None without ``hessian``.
    d2 : (N, M) float
        Every pair's squared Mahalanobis distance (masked or not).
    pd : (M,) bool
        Every ``S_n`` positive definite.
    B : (M, 6, 6) float
        With ``sandwich``: ``sum w^2 J^T S^-1 J`` (the covariance of the score), as a 6th value.

    The same numbers (to rounding; tested) in either of :class:`MLProblem`'s evaluations (the compiled pass
    of many problems, the matrix form of few).
    """
    if not prob.small:
        return _ml_terms_many(prob, R, t, mask, loss, f2, exact, newton, hessian, sandwich)
    if prob.kernel is not None:
        return run_terms(prob.kernel, prob.pp, prob.pa, prob.cp, prob.ca, R, t, mask, loss, f2, exact, newton,
                         hessian, sandwich)
    if prob.shape[1] > ML_POINT_BLOCK and not (newton and loss == "huber"):
        return _ml_terms_by_points(prob, R, t, mask, loss, f2, exact, newton, hessian, sandwich)
    return _ml_terms_small(prob, R, t, mask, loss, f2, exact, newton, hessian, sandwich)


def _weights_and_cost(d2: np.ndarray, mask: np.ndarray, loss: str, f2: float, axis: int):
    """The IRLS weights ``w = mask rho'(d2 / f2)`` and the cost ``0.5 f2 sum mask rho`` over the points'
    ``axis`` (the linear loss: ``mask`` and ``0.5 sum mask d2``) of the matrix form (the compiled pass of many
    problems has the same arithmetic, point by point)."""
    if loss == "linear":
        return mask, 0.5 * (mask * d2).sum(axis)
    rho, drho = _rho(d2 / f2, loss)
    return drho * mask, 0.5 * f2 * (mask * rho).sum(axis)


def _ml_terms_by_points(prob, R, t, mask, loss, f2, exact, newton, hessian, sandwich):
    """:func:`ml_terms` in the matrix form of problems with many points, :data:`ML_POINT_BLOCK` points at a
    time: every term is a sum over the points (``d2`` a column of them, ``pd`` their conjunction), so the
    temporaries are those of a block (a 10,000-pair problem: ~10 MiB at once otherwise). Not with the Huber
    loss's Newton curvature, whose use depends on the count of all the points in the linear zone."""
    N = prob.shape[1]
    parts = [_ml_terms_small(prob.points(slice(a, min(a + ML_POINT_BLOCK, N))), R, t,
                             mask[a:a + ML_POINT_BLOCK], loss, f2, exact, newton, hessian, sandwich)
             for a in range(0, N, ML_POINT_BLOCK)]
    cost, g = sum(p[0] for p in parts), sum(p[1] for p in parts)
    H = None if not hessian else sum(p[2] for p in parts)
    d2 = np.concatenate([p[3] for p in parts])
    pd = np.logical_and.reduce([p[4] for p in parts])
    if sandwich and hessian:  # (as _ml_terms_small: no matrices without the Hessian)
        return cost, g, H, d2, pd, sum(p[5] for p in parts)
    return cost, g, H, d2, pd


def _ml_terms_many(prob, R, t, mask, loss, f2, exact, newton, hessian, sandwich):
    """:func:`ml_terms` of many problems: the compiled pass over each trial's points
    (:mod:`pipeline.estimation.compiled`, imported here: it brings numba)."""
    from pipeline.estimation.compiled import ml_terms_compiled

    return ml_terms_compiled(prob.pp, prob.pa, prob.cp, prob.ca, R, t, mask, loss, f2, exact, newton, hessian,
                             sandwich)


#: :func:`_ml_terms_small`: the cross product by index (``(a x b)_i = a_{i+1} b_{i+2} - a_{i+2} b_{i+1}``) and
#: ``K = [-I, skew(q)]`` as a constant with ``skew(q)``'s entries (rows, columns, component of q, sign) set.
_CYC1, _CYC2 = np.array([1, 2, 0]), np.array([2, 0, 1])
_K_BASE = np.hstack([-np.eye(3), np.zeros((3, 3))])
_K_ROWS, _K_COLS = np.array([0, 0, 1, 1, 2, 2]), np.array([4, 5, 3, 5, 3, 4])
_K_SRC, _K_SIGN = np.array([2, 1, 2, 0, 1, 0]), np.array([-1.0, 1.0, 1.0, -1.0, -1.0, 1.0])


def _whiten_small(S: np.ndarray, r: np.ndarray):
    """``W = S^-1``, ``u = W r``, ``d2 = r^T W r`` (M, N, ...) and ``pd`` (M,): every ``S_n`` of a problem
    positive definite (Sylvester's criterion) and its ``d2`` finite; an ``S_n`` that is not is replaced by
    ``I`` (its problem not pd)."""
    a = S[..., 0, 0]
    pd_n = (a > 0) & (a * S[..., 1, 1] - S[..., 0, 1] ** 2 > 0) & (np.linalg.det(S) > 0)
    every = pd_n.all()
    W = np.linalg.inv(S if every else np.where(pd_n[..., None, None], S, np.eye(3)))  # (all: the usual case)
    u = (W @ r[..., None])[..., 0]
    d2 = np.einsum("mni,mni->mn", u, r)
    return W, u, d2, (pd_n.all(1) if not every else np.ones(len(S), dtype=bool)) & np.isfinite(d2).all(1)


def _ml_terms_small(prob, R, t, mask, loss, f2, exact, newton, hessian, sandwich):
    """:func:`ml_terms` on (M, N, ...) arrays (few problems: fewer, larger numpy calls)."""
    pp, pa = prob.pp, prob.pa
    Rt = np.swapaxes(R, -1, -2)
    q = pa @ Rt + t[:, None, :]
    r = pp - q
    Ca = R[:, None] @ prob.ca @ Rt[:, None]
    S = prob.cp + Ca
    W, u, d2, pd = _whiten_small(S, r)
    m = mask.T
    w, cost = _weights_and_cost(d2, m, loss, f2, 1)
    x = q + (Ca @ u[..., None])[..., 0] if exact else q
    uv = np.concatenate([-u, u[..., _CYC1] * x[..., _CYC2] - u[..., _CYC2] * x[..., _CYC1]], axis=2)  # [-u, u x x]
    g = np.einsum("mn,mnk->mk", w, uv)
    if not hessian:
        return cost, g, None, d2.T, pd
    K = np.broadcast_to(_K_BASE, q.shape + (6,)).copy()  # [-I, skew(q)]
    K[..., _K_ROWS, _K_COLS] = q[..., _K_SRC] * _K_SIGN
    KWK = np.swapaxes(K, -1, -2) @ (W @ K)  # (M, N, 6, 6)
    H = np.einsum("mn,mnij->mij", w, KWK)
    if sandwich:
        return cost, g, H, d2.T, pd, (H.copy() if loss == "linear" else np.einsum("mn,mnij->mij", w * w, KWK))
    if newton and loss == "huber":
        lin = (d2 > f2) & (m > 0)
        k = np.flatnonzero(lin.any(1) & (lin.sum(1) * 3 <= m.sum(1)))
        if len(k):
            ck = np.where(lin[k], w[k] / np.where(lin[k], d2[k], 1.0), 0.0)
            u6 = uv[k]  # (K, N, 6)
            H[k] -= np.swapaxes(u6 * ck[..., None], 1, 2) @ u6
    return cost, g, H, d2.T, pd


def ml_covariance(prob: MLProblem, R: np.ndarray, t: np.ndarray, mask: np.ndarray, loss: str = "linear",
                  f2: float = 1.0) -> np.ndarray:
    """The covariance (M, 6, 6) of a (robust) maximum-likelihood estimate at ``(R, t)``.

    With the IRLS weights ``w_n = mask_n rho'(d_n^2 / f2)`` at the solution,
    the M-estimator's sandwich ``A^-1 B A^-1`` with ``A = sum w J^T S^-1 J``
    and ``B = sum w^2 J^T S^-1 J`` (the score ``w J^T S^-1 r`` has covariance
    ``w^2 J^T S^-1 J``); for the Gaussian loss (or no pair beyond the Huber
    corner) ``A = B``, the Fisher information, and the covariance its inverse.
    NaN where ``A`` is singular.
    """
    _, _, A, _, _, B = ml_terms(prob, R, t, mask, loss, f2, sandwich=True)
    with np.errstate(all="ignore"):
        Ai = np.linalg.inv(A)
        return _sym(Ai if loss == "linear" else Ai @ B @ Ai)


def _solve6(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``H^-1 g`` for (K, 6, 6) and (K, 6); NaN rows where ``H`` is singular or not finite."""
    try:
        return np.linalg.solve(H, g[..., None])[..., 0]
    except np.linalg.LinAlgError:
        out = np.full(g.shape, np.nan)
        for k in range(len(H)):
            try:
                out[k] = np.linalg.solve(H[k], g[k])
            except np.linalg.LinAlgError:
                pass
        return out


def solve_ml(prob: MLProblem, R: np.ndarray, t: np.ndarray, mask: np.ndarray, loss: str = "linear", f2: float = 1.0,
             *, max_iter: int = 50, tol: float = 1e-5, exact: bool = True, newton_after: int = 0, active=None,
             on_iteration=None, check=None):
    """Levenberg-Marquardt on the cost of :func:`ml_terms`, M problems at once (one is the batch of one).

    Every problem has its own damping ``lam`` (0 at first: Gauss-Newton's
    step): the step solves ``(H + lam diag(H)) delta = -g`` and is accepted
    where it does not raise *the same cost* (``lam`` / 10, 0 below
    :data:`LM_LAMBDA_MIN`), else ``lam`` x 10 (at least :data:`LM_LAMBDA0`)
    and retry. A problem has
    converged when the Gauss-Newton step to the stationary point is below
    ``tol`` in the metric of ``H`` (the Newton decrement ``sqrt(g^T H^-1 g)``:
    for the Gaussian loss, ``H`` is the Fisher information, so this is the
    distance to the stationary point in sigmas of the estimate); it stops
    unconverged at ``max_iter`` or when ``lam`` exceeds :data:`LM_LAMBDA_MAX`.

    Parameters
    ----------
    prob : MLProblem
    R : (M, 3, 3), t : (M, 3)
        The start.
    mask : (N, M) float
    loss, f2, exact
        As in :func:`ml_terms`.
    max_iter : int
    tol : float
        Stationarity threshold, sigmas.
    newton_after : int
        Iterations after which the Huber loss's Newton curvature is used.
    active : (M,) bool, optional
        The problems to solve (the others are returned at their start, ``ok`` False).
    on_iteration : callable, optional
        ``on_iteration(R, t, cost)`` at the start and after every iteration (for one problem's history).
    check : callable, optional
        ``check(H, iteration)`` before every step (a single problem's rank test).

    Returns
    -------
    R : (M, 3, 3), t : (M, 3)
    converged : (M,) bool
    iterations : (M,) int
    cost : (M,) float
    d2 : (N, M) float
        Squared Mahalanobis distances at the solution.
    H : (M, 6, 6) float
        The Gauss-Newton matrix at the solution (the Fisher information for
        ``loss="linear"``).
    ok : (M,) bool
        Finite, positive-definite problems (the others are left at their start).
    """
    M = R.shape[0]
    R, t = np.array(R, dtype=float), np.array(t, dtype=float)
    cost, g, H, d2, ok = ml_terms(prob, R, t, mask, loss, f2, exact=exact)
    ok &= np.isfinite(cost) & np.all(np.isfinite(g), axis=1)
    if active is not None:
        ok &= active
    if on_iteration is not None:
        on_iteration(R, t, cost)
    lam = np.zeros(M)
    conv = np.zeros(M, dtype=bool)
    iters = np.zeros(M, dtype=int)
    act = np.flatnonzero(ok)
    cur, sub, sub_mask = np.arange(M), prob, mask
    tol2 = tol * tol
    for it in range(max_iter):
        if len(act) == 0:
            break
        every = len(act) == M  # every problem still iterating: no gathers
        Ha, ga = (H, g) if every else (H[act], g[act])
        if check is not None:
            check(Ha, it + 1)
        with np.errstate(all="ignore"):
            d0 = _solve6(Ha, ga)
            dec2 = (d0 * ga).sum(axis=1)
        done = (dec2 >= 0) & (dec2 <= tol2)
        bad = ~np.isfinite(dec2)
        if done.any() or bad.any():
            conv[act[done]] = True
            ok[act[bad]] = False
            go = ~done & ~bad
            act, d0 = act[go], d0[go]
            if len(act) == 0:
                break
            if len(act) <= len(cur) // 2:
                cur, sub, sub_mask = act, prob.take(act), mask[:, act]
        delta = -d0
        lam_a = lam[act]
        damped = np.flatnonzero(lam_a > 0)
        if len(damped):
            k = act[damped]
            Hk = H[k]
            with np.errstate(all="ignore"):
                delta[damped] = -_solve6(Hk + lam[k, None, None] * np.einsum("kii->ki", Hk)[:, :, None] * np.eye(6),
                                         g[k])
        if len(act) == len(cur):  # the current problems are the active ones
            pos = slice(None)
            Rn, tn = _apply_step(R[act] if len(act) < M else R, t[act] if len(act) < M else t, delta)
        else:
            Rn, tn = R[cur].copy(), t[cur].copy()
            pos = np.searchsorted(cur, act)
            Rn[pos], tn[pos] = _apply_step(R[act], t[act], delta)
        c2, g2, H2, d22, ok2 = ml_terms(sub, Rn, tn, sub_mask, loss, f2, exact=exact, newton=it >= newton_after)
        c2p = c2[pos]
        acc = ok2[pos] & (c2p <= cost[act])  # (a NaN cost is never <=)
        if acc.all():
            ia, pa_ = act, pos
            lam[act] = np.where(lam_a * 0.1 < LM_LAMBDA_MIN, 0.0, lam_a * 0.1)
        else:
            ia = act[acc]
            pa_ = np.flatnonzero(acc) if isinstance(pos, slice) else pos[acc]
            lam[ia] = np.where(lam[ia] * 0.1 < LM_LAMBDA_MIN, 0.0, lam[ia] * 0.1)
            rej = act[~acc]
            lam[rej] = np.maximum(lam[rej] * 10.0, LM_LAMBDA0)
        if isinstance(pa_, slice) and len(act) == M:
            R, t, cost, g, H = Rn, tn, c2, g2, H2
            d2 = d22
        else:
            R[ia], t[ia], cost[ia], g[ia], H[ia] = Rn[pa_], tn[pa_], c2[pa_], g2[pa_], H2[pa_]
            d2[:, ia] = d22[:, pa_]
        iters[act] += 1
        if on_iteration is not None:
            on_iteration(R, t, cost)
        if not acc.all():
            act = act[lam[act] <= LM_LAMBDA_MAX]
    return R, t, conv & ok, iters, cost, d2, H, ok
