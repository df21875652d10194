"""The batched math of the estimators: normal equations, covariances and residual Jacobians.

Every function works on leading batch dimensions (one problem is the batch
of none, or of one), so the single estimates of
:mod:`pipeline.estimation.estimators` and their vectorised Monte-Carlo
forms (``estimate_batch``) run on the same code:

* the paper's Gauss-Newton (eqs 4-6): :func:`euler_zyx_partials`,
  :func:`paper_residual_and_jacobian` (one problem, the definition) and
  :func:`paper_normal_equations` (``J^T J``, ``J^T f`` from the point sets'
  moments), :func:`euler_cov_to_xi_cov`;
* the closed form: :func:`unit_weight_covariance`;
* the weighted maximum likelihood: :func:`weighted_normal_equations` (IRLS
  weights of a robust loss), with :func:`whitened_residuals_and_jacobian` the
  same residual in the whitened form a least-squares solver takes.

Frames, units and the ``xi`` convention are those of
:mod:`pipeline.estimation.estimators`. Pure numpy; no file I/O.
"""

from __future__ import annotations

import numpy as np

from cameras.transforms import apply_T, exp_so3, skew

__all__ = [
    "inverse_sym3",
    "euler_zyx_partials",
    "euler_zyx_rate_matrix",
    "euler_cov_to_xi_cov",
    "paper_residual_and_jacobian",
    "paper_normal_equations",
    "residual_jacobian_xi",
    "unit_weight_covariance",
    "whitened_residuals_and_jacobian",
    "weighted_normal_equations",
]

_EX, _EY, _EZ = np.eye(3)
_SKEW_EX, _SKEW_EY, _SKEW_EZ = skew(_EX), skew(_EY), skew(_EZ)
#: The robust losses (scipy's names).
_LOSSES = ("linear", "huber", "cauchy")


# --------------------------------------------------------------------------
# batched linear algebra
# --------------------------------------------------------------------------


def _sym(C: np.ndarray) -> np.ndarray:
    return 0.5 * (C + np.swapaxes(C, -1, -2))


def inverse_sym3(S: np.ndarray) -> np.ndarray:
    """Inverses of symmetric (..., 3, 3) matrices by cofactors (no positive-definiteness check)."""
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    e, f, i = S[..., 1, 1], S[..., 1, 2], S[..., 2, 2]
    A, B, C = e * i - f * f, c * f - b * i, b * f - c * e
    out = np.empty(S.shape)
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = A, B, C
    out[..., 1, 0], out[..., 2, 0] = B, C
    out[..., 1, 1] = a * i - c * c
    out[..., 1, 2] = out[..., 2, 1] = c * b - a * f
    out[..., 2, 2] = a * e - b * b
    out /= (a * A + b * B + c * C)[..., None, None]
    return out


def _rotate_covs(R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``R C_n R^T`` for (M, 3, 3) rotations and (M, N, 3, 3) covariances (one matmul a trial)."""
    M, N = C.shape[:2]
    A = (R @ np.swapaxes(C, 1, 2).reshape(M, 3, 3 * N)).reshape(M, 3, N, 3).transpose(0, 2, 1, 3)
    return (A.reshape(M, N * 3, 3) @ np.swapaxes(R, 1, 2)).reshape(M, N, 3, 3)


# --------------------------------------------------------------------------
# ZYX Euler angles (paper's eq 2)
# --------------------------------------------------------------------------


def euler_zyx_partials(phi_zyx) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rotations ``R = Rz(phi) Ry(theta) Rx(psi)`` and their analytic partials, (..., 3) -> 4 x (..., 3, 3).

    Parameters
    ----------
    phi_zyx : (..., 3) float, rad
        ``[phi, theta, psi]``.

    Returns
    -------
    R, dR_dphi, dR_dtheta, dR_dpsi : (..., 3, 3) float
        ``dR/dphi = skew(e_z) R``, ``dR/dtheta = Rz skew(e_y) Ry Rx``,
        ``dR/dpsi = R skew(e_x)``.
    """
    ang = np.asarray(phi_zyx, dtype=float)
    a, b, c = ang[..., 0], ang[..., 1], ang[..., 2]
    # elementary rotations written out (the same R as cameras.transforms.euler_zyx_to_R,
    # which a test checks; scipy's per-call overhead dominated the iteration)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    shape = ang.shape[:-1] + (3, 3)
    Rz, Ry, Rx = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    Rz[..., 0, 0], Rz[..., 0, 1], Rz[..., 1, 0], Rz[..., 1, 1], Rz[..., 2, 2] = ca, -sa, sa, ca, 1.0
    Ry[..., 0, 0], Ry[..., 0, 2], Ry[..., 1, 1], Ry[..., 2, 0], Ry[..., 2, 2] = cb, sb, 1.0, -sb, cb
    Rx[..., 0, 0], Rx[..., 1, 1], Rx[..., 1, 2], Rx[..., 2, 1], Rx[..., 2, 2] = 1.0, cc, -sc, sc, cc
    RyRx = Ry @ Rx
    R = Rz @ RyRx
    return R, _SKEW_EZ @ R, Rz @ _SKEW_EY @ RyRx, R @ _SKEW_EX


def euler_zyx_rate_matrix(phi_zyx) -> np.ndarray:
    """Map ZYX Euler-angle rates to the spatial (planned-frame) angular velocity, (..., 3) -> (..., 3, 3).

    For ``R = Rz(phi) Ry(theta) Rx(psi)``, ``dR R^T = skew(omega)`` with
    ``omega = E @ [dphi, dtheta, dpsi]`` and::

        E = [e_z, Rz(phi) e_y, Rz(phi) Ry(theta) e_x]
          = [[0, -sin(phi), cos(phi) cos(theta)],
             [0,  cos(phi), sin(phi) cos(theta)],
             [1,  0,        -sin(theta)        ]]

    ``E`` is singular at ``theta = +-pi/2`` (gimbal lock).

    Parameters
    ----------
    phi_zyx : (..., 3) float, rad

    Returns
    -------
    E : (..., 3, 3) float
    """
    ang = np.asarray(phi_zyx, dtype=float)
    a, b = ang[..., 0], ang[..., 1]
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    E = np.zeros(ang.shape[:-1] + (3, 3))
    E[..., 0, 1], E[..., 0, 2] = -sa, ca * cb
    E[..., 1, 1], E[..., 1, 2] = ca, sa * cb
    E[..., 2, 0], E[..., 2, 2] = 1.0, -sb
    return E


def euler_cov_to_xi_cov(x: np.ndarray, cov_x: np.ndarray) -> np.ndarray:
    """Map covariances of the paper's pose vector to the ``xi`` convention, (..., 6), (..., 6, 6) -> (..., 6, 6).

    With ``x = [t, Phi]`` and ``T = exp_se3(xi) @ T(x)``, a small change
    ``dx = [dt, dPhi]`` corresponds to ``omega = E(Phi) dPhi`` and (since the
    decoupled left perturbation moves the translation by ``rho + omega x t``)
    ``rho = dt + skew(t) @ omega``. Hence ``xi = M dx`` with::

        M = [[I, skew(t) E],
             [0, E        ]]

    and ``cov_xi = M cov_x M^T``.

    Parameters
    ----------
    x : (..., 6) float
        ``[x, y, z, phi, theta, psi]`` (mm, rad).
    cov_x : (..., 6, 6) float
        Covariance of ``x`` (mm^2, mm rad, rad^2).

    Returns
    -------
    cov_xi : (..., 6, 6) float
    """
    x = np.asarray(x, dtype=float)
    E = euler_zyx_rate_matrix(x[..., 3:])
    M = np.zeros(x.shape[:-1] + (6, 6))
    M[..., :3, :3] = np.eye(3)
    M[..., :3, 3:] = skew(x[..., :3]) @ E
    M[..., 3:, 3:] = E
    return _sym(M @ np.asarray(cov_x, dtype=float) @ np.swapaxes(M, -1, -2))


# --------------------------------------------------------------------------
# the paper's Gauss-Newton (section 3.1, eqs 4-6): residual, normal equations
# --------------------------------------------------------------------------


def paper_residual_and_jacobian(x, p_planned, p_actual) -> tuple[np.ndarray, np.ndarray]:
    """The paper's residual ``f`` (eq 4) and Jacobian ``J_f`` (eq 5), one problem.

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
    return _paper_f_J(x, p_planned, p_actual, euler_zyx_partials(x[3:]))


def _paper_f_J(x, p_planned, p_actual, partials, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`paper_residual_and_jacobian` with the Euler partials at ``x`` given (``J`` only with ``jacobian``)."""
    n = len(p_actual)
    R, *dRs = partials
    f = (p_planned - x[:3] - p_actual @ R.T).ravel()
    if not jacobian:
        return f, None
    J = np.empty((3 * n, 6))
    J[:, :3] = -np.tile(np.eye(3), (n, 1))
    for j, dR in enumerate(dRs):
        J[:, 3 + j] = -(p_actual @ dR.T).ravel()
    return f, J


def _paper_moments(pp: np.ndarray, pa: np.ndarray) -> tuple:
    """The point sets' moments the normal equations of eqs 4-6 reduce to: ``(N, sum pa, sum pp,
    sum pa pa^T, sum pp pa^T)``, over the points of (..., N, 3) arrays."""
    return (pp.shape[-2], pa.sum(-2), pp.sum(-2), np.swapaxes(pa, -1, -2) @ pa, np.swapaxes(pp, -1, -2) @ pa)


def paper_normal_equations(x: np.ndarray, moments: tuple, partials=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``J_f^T J_f`` and ``J_f^T f`` of eqs 4-5 at pose vectors ``x`` (..., 6), from the moments.

    ``J^T J`` and ``J^T f`` are sums over the points, which reduce to the
    point sets' moments (``N``, ``sum pa``, ``sum pp``, ``sum pa pa^T``,
    ``sum pp pa^T``; :func:`_paper_moments`), so an iteration costs the same
    for any N. ``pinv(J) f = (J^T J)^-1 J^T f`` for a full-rank ``J`` (eq 6).

    ``partials``: :func:`euler_zyx_partials` at ``x``, when already computed.

    Returns
    -------
    JtJ : (..., 6, 6) float
    Jtf : (..., 6) float
    R : (..., 3, 3) float
        The rotation of ``x``.
    """
    N, S1, Sp, S2, X = moments
    R, *dR = euler_zyx_partials(x[..., 3:]) if partials is None else partials
    D = np.stack(dR, axis=-3)  # (..., 3, 3, 3): D[..., k, :, :] = dR / d angle_k
    lead = x.shape[:-1]
    t = x[..., :3]
    Bt = (D @ S1[..., None, :, None])[..., 0]  # row k = dR_k S1 (column k of J^T J's top-right block)
    D9 = D.reshape(lead + (3, 9))
    JtJ = np.empty(lead + (6, 6))
    JtJ[..., :3, :3] = N * np.eye(3)
    JtJ[..., :3, 3:] = np.swapaxes(Bt, -1, -2)
    JtJ[..., 3:, :3] = Bt
    JtJ[..., 3:, 3:] = D9 @ np.swapaxes((D @ S2[..., None, :, :]).reshape(lead + (3, 9)), -1, -2)  # tr(dR_k^T dR_l S2)
    Jtf = np.empty(lead + (6,))
    Jtf[..., :3] = -(Sp - N * t - (R @ S1[..., None])[..., 0])
    Jtf[..., 3:] = -((D9 @ (X - R @ S2).reshape(lead + (9, 1)))[..., 0] - (Bt @ t[..., None])[..., 0])
    return JtJ, Jtf, R


def _paper_covariance(x: np.ndarray, R: np.ndarray, JtJ: np.ndarray, pp: np.ndarray, pa: np.ndarray):
    """``sigma^2 (J^T J)^-1`` at the solution, ``sigma^2 = |f|^2 / (3N - 6)``, mapped to ``xi``; (cov, sigma2)."""
    r = pp - pa @ np.swapaxes(R, -1, -2) - x[..., None, :3]
    sigma2 = np.einsum("...ni,...ni->...", r, r) / (3 * pp.shape[-2] - 6)
    with np.errstate(all="ignore"):
        cov_x = np.asarray(sigma2)[..., None, None] * np.linalg.inv(JtJ)
    return euler_cov_to_xi_cov(x, cov_x), sigma2


# --------------------------------------------------------------------------
# residuals of T_planned_actual (closed form and weighted ML)
# --------------------------------------------------------------------------


def residual_jacobian_xi(T_planned_actual, p_actual) -> np.ndarray:
    """Jacobian of ``r_i = p_planned_i - T p_actual_i`` w.r.t. the left perturbation.

    For ``T(xi) = exp_se3(xi) @ T_hat`` with the decoupled ``exp_se3``,
    ``T(xi) p = R_d q + rho`` where ``q = T_hat p`` and ``R_d = exp_so3(omega)``
    (the translation of ``T_hat`` is rotated by ``R_d``, ``rho`` is not), so at
    ``xi = 0``::

        d r_i / d rho   = -I
        d r_i / d omega = -d(R_d q_i)/d omega = +skew(q_i)

    i.e. ``d r_i / d xi = -[I, -skew(T_hat p_actual_i)]``. The estimators' normal
    equations (:func:`unit_weight_covariance`, :func:`weighted_normal_equations`)
    are sums of ``J_i^T W_i J_i`` with this ``J_i``, written out.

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
    J = np.zeros(q.shape[:-1] + (3, 6))
    J[..., :, :3] = -np.eye(3)
    J[..., :, 3:] = skew(q)
    return J


def unit_weight_covariance(R: np.ndarray, t: np.ndarray, pp: np.ndarray, pa: np.ndarray, w: np.ndarray | None = None):
    """``sigma^2 (sum w_i J_i^T J_i)^-1`` of a (weighted) least-squares fit, ``sigma^2 = sum w_i |r_i|^2 / (3N' - 6)``.

    ``J_i`` as in :func:`residual_jacobian_xi` (``N'`` counts positive
    weights), so ``sum w J^T J = [[sum w I, -skew(sum w q)], [skew(sum w q),
    tr(Q) I - Q]]`` with ``q_i = R pa_i + t`` and ``Q = sum w q q^T``.

    Parameters
    ----------
    R : (..., 3, 3), t : (..., 3)
    pp, pa : (..., N, 3) float, mm
    w : (..., N) float, optional

    Returns
    -------
    cov : (..., 6, 6) float
    sigma2 : (...,) float, mm^2
    H : (..., 6, 6) float
        ``sum w J^T J``.
    """
    q = pa @ np.swapaxes(R, -1, -2) + t[..., None, :]
    r = pp - q
    w = np.ones(pp.shape[:-1]) if w is None else np.asarray(w, dtype=float)
    wq = w[..., None] * q
    sq = wq.sum(-2)
    qq = np.swapaxes(wq, -1, -2) @ q
    H = np.empty(q.shape[:-2] + (6, 6))
    H[..., :3, :3] = w.sum(-1)[..., None, None] * np.eye(3)
    S = skew(sq)
    H[..., :3, 3:] = -S
    H[..., 3:, :3] = S
    H[..., 3:, 3:] = np.trace(qq, axis1=-2, axis2=-1)[..., None, None] * np.eye(3) - qq
    n_eff = np.count_nonzero(w > 0, axis=-1)
    sigma2 = (w * (r * r).sum(-1)).sum(-1) / (3 * n_eff - 6)
    with np.errstate(all="ignore"):
        cov = _sym(np.asarray(sigma2)[..., None, None] * np.linalg.inv(H))
    return cov, sigma2, H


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
    """Lower Cholesky factors of ``S_i = Cp_i + R Ca_i R^T``, (N, 3, 3); raises naming the rows that are not PD."""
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
    """Whitened residuals and their Jacobian w.r.t. the left perturbation (a least-squares solver's form).

    ``e_i = L_i^-1 r_i`` with ``r_i = p_planned_i - T p_actual_i`` and ``L_i``
    the (frozen) lower Cholesky factor of the residual covariance ``S_i``;
    ``A_i = L_i^-1 d r_i/d xi`` (see :func:`residual_jacobian_xi`). The weighted
    estimator solves the same problem through its normal equations
    (:func:`weighted_normal_equations`: ``sum A^T A = sum J^T S^-1 J``,
    ``sum A^T e = sum J^T S^-1 r``), with ``S`` re-evaluated at every iterate
    (with the current ``R``) but held when linearising, as in iteratively
    re-weighted least squares; the extra terms of ``dS/dR`` have zero mean at the truth.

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


def weighted_normal_equations(pp, pa, cp, ca, R, t, mask, loss: str = "linear", f2: float = 1.0,
                              newton: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whitened normal equations of the weighted cost at ``(R, t)``, M problems at once.

    ``S_n = cp_n + R ca_n R^T`` evaluated at ``R`` and held (IRLS),
    ``W_n = S_n^-1``, the residual ``r_n = pp_n - q_n`` with ``q_n = R pa_n + t``
    and its Jacobian ``J_n = [-I, skew(q_n)]`` (:func:`residual_jacobian_xi`);
    each pair weighted by ``mask_n rho'(d_n^2 / f2)`` with ``d_n^2 = r_n^T W_n r_n``
    (the robust loss's IRLS weight).

    With ``newton`` (Huber loss), trials whose pairs lie mostly in the loss's
    quadratic zone get Newton's curvature instead of IRLS's: where the loss is
    linear (z > 1) it has none along the residual, ``H_n -= rho'/d^2 u u^T`` with
    ``u = J^T W r``; the same stationary point, reached quadratically near it;
    only where at most a third of the pairs are in the linear zone (H stays
    well positive).

    Parameters
    ----------
    pp, pa : (M, N, 3) float, mm
    cp, ca : (M, N, 3, 3) float, mm^2
    R : (M, 3, 3), t : (M, 3)
    mask : (M, N) float
        1 for the pairs in the cost, 0 for the others.
    loss : {"linear", "huber", "cauchy"}
    f2 : float
        The loss scale squared (Mahalanobis units).

    Returns
    -------
    H : (M, 6, 6)
        ``sum_n w_n J_n^T W_n J_n``.
    g : (M, 6)
        ``sum_n w_n J_n^T W_n r_n`` (the step is ``-H^-1 g``).
    d2 : (M, N)
        Squared Mahalanobis distances of every pair (masked or not).
    """
    M, N = pp.shape[:2]
    W = inverse_sym3(cp + _rotate_covs(R, ca))
    q = pa @ np.swapaxes(R, 1, 2) + t[:, None]
    r = pp - q
    Wr = (W @ r[..., None])[..., 0]
    d2 = np.einsum("mni,mni->mn", r, Wr)
    w = mask if loss == "linear" else _rho(d2 / f2, loss)[1] * mask
    Ww = W * w[..., None, None]
    Wwr = Wr * w[..., None]
    Q = skew(q)
    WQ = Ww @ Q
    H = np.empty((M, 6, 6))
    H[:, :3, :3] = Ww.sum(1)
    Htr = -WQ.sum(1)
    H[:, :3, 3:] = Htr
    H[:, 3:, :3] = np.swapaxes(Htr, 1, 2)
    Qs = np.swapaxes(Q.reshape(M, N * 3, 3), 1, 2)  # (M, 3, 3N): sum_n Q_n^T X_n = Qs @ X stacked
    H[:, 3:, 3:] = Qs @ WQ.reshape(M, N * 3, 3)
    g = np.empty((M, 6))
    g[:, :3] = -Wwr.sum(1)
    g[:, 3:] = (Qs @ Wwr.reshape(M, N * 3, 1))[..., 0]
    if newton and loss == "huber":
        lin = (d2 / f2 > 1.0) & (mask > 0)
        if lin.any():
            k = np.flatnonzero(lin.any(1) & (lin.sum(1) * 3 <= mask.sum(1)))
            lk = lin[k]
            c = np.where(lk, w[k] / np.where(lk, d2[k], 1.0), 0.0)
            u = np.concatenate([-Wr[k], -np.cross(q[k], Wr[k])], axis=2)  # (K, N, 6)
            H[k] -= np.einsum("mn,mni,mnj->mij", c, u, u)
    return H, g, d2


def _apply_step(R: np.ndarray, t: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``exp_se3(delta) @ T`` on rotation and translation parts, (M, ...) batched."""
    Rd = exp_so3(delta[..., 3:])
    return Rd @ R, (Rd @ t[..., None])[..., 0] + delta[..., :3]
