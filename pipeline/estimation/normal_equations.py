"""The batched math of the estimators: normal equations, covariances and residual Jacobians.

Every function works on leading batch dimensions (one problem is the batch
of none, or of one), so the single estimates of
:mod:`pipeline.estimation.estimators` and their vectorised Monte-Carlo
forms (``estimate_batch``) run on the same code:

* the paper's Gauss-Newton (eqs 4-6): :func:`euler_zyx_partials`,
  :func:`paper_residual_and_jacobian` (one problem, the definition) and
  :func:`paper_normal_equations` (``J^T J``, ``J^T f`` from the point sets'
  moments), :func:`euler_cov_to_xi_cov`;
* the closed form: :func:`unit_weight_covariance`, and for every unweighted
  fit the honest covariance under the points' own covariances,
  :func:`sandwich_covariance`;
* the weighted maximum likelihood's residual: :func:`residual_jacobian_xi`,
  the robust losses and the pose update its solver takes, and
  :func:`whitened_residuals_and_jacobian`, the same residual in the whitened
  form a least-squares solver takes (``scipy.optimize.least_squares``, the
  peer of ``benchmarks/bench_estimators.py``). Its exact cost, gradient and
  Gauss-Newton matrix and the batched Levenberg-Marquardt on them
  (:func:`~pipeline.estimation.ml_solver.ml_terms`,
  :func:`~pipeline.estimation.ml_solver.solve_ml`) are in
  :mod:`pipeline.estimation.ml_solver`, which builds on this module.

Frames, units and the ``xi`` convention are those of
:mod:`pipeline.estimation.estimators`. Numpy (the sandwich of many fits in a compiled pass); no file I/O.
"""

from __future__ import annotations

import math

import numpy as np

from cameras.transforms import apply_T, exp_so3, skew
from pipeline.estimation.ml_aot import aot_sandwich, run_sandwich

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
    "sandwich_covariance",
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
    if ang.shape == (3,):  # one rotation: Python floats (numpy's per-call cost dominates a 3x3)
        ca, sa, cb, sb, cc, sc = (f(v) for v in ang.tolist() for f in (math.cos, math.sin))
        Rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
        RyRx = np.array([[cb, sb * sc, sb * cc], [0.0, cc, -sc], [-sb, cb * sc, cb * cc]])
        R = Rz @ RyRx
        dRy = np.array([[-sb, cb * sc, cb * cc], [0.0, 0.0, 0.0], [-cb, -sb * sc, -sb * cc]])  # d(Ry Rx)/d theta
        return R, _SKEW_EZ @ R, Rz @ dRy, R @ _SKEW_EX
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


def paper_step_constants(moments: tuple) -> tuple:
    """What :func:`paper_step` needs of one problem's :func:`_paper_moments`, as Python floats:
    ``N``, ``sum pa``, ``sum pp``, ``Sc^-1`` (rows) with ``Sc = tr(C_aa) I - C_aa`` and the centred
    ``C_pa = sum (pp - mean pp)(pa - mean pa)^T`` (rows), ``C_aa`` likewise of ``pa``.
    Raises ``numpy.linalg.LinAlgError`` when ``Sc`` is singular (collinear points)."""
    N, S1, Sp, S2, X = moments
    c = S1 / N
    Caa = S2 - np.outer(S1, c)
    Sc = np.trace(Caa) * np.eye(3) - Caa
    return float(N), S1.tolist(), Sp.tolist(), np.linalg.inv(Sc).tolist(), (X - np.outer(Sp, c)).tolist()


def euler_zyx_R_floats(phi: float, theta: float, psi: float) -> tuple[list, tuple]:
    """``R = Rz(phi) Ry(theta) Rx(psi)`` of one pose in Python floats (rows), and ``(cos, sin)`` of phi and
    theta; NaN where an angle is not finite. The rotation of :func:`euler_zyx_partials`."""
    if not (math.isfinite(phi) and math.isfinite(theta) and math.isfinite(psi)):
        nan = math.nan
        return [[nan] * 3 for _ in range(3)], (nan, nan, nan, nan)
    ca, sa, cb, sb, cc, sc = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), math.cos(psi), \
        math.sin(psi)
    R = [[ca * cb, ca * sb * sc - sa * cc, ca * sb * cc + sa * sc],
         [sa * cb, sa * sb * sc + ca * cc, sa * sb * cc - ca * sc],
         [-sb, cb * sc, cb * cc]]
    return R, (ca, sa, cb, sb)


def paper_step(x: list, R: list, trig: tuple, constants: tuple, beta: float) -> list:
    """The step ``beta (J^T J)^-1 J^T f`` of eq 6 at one pose vector ``x`` (6 Python floats), in Python floats.

    The normal equations of :func:`paper_normal_equations` (tested equal), solved through their
    structure rather than as a 6x6 system. With ``J_i = [-I, skew(q_i) E]`` (``q_i = R pa_i``, ``E``
    the Euler-rate matrix of :func:`euler_zyx_rate_matrix`) the translation block is ``N I``; its
    Schur complement is ``E^T R Sc R^T E`` (``Sc`` of :func:`paper_step_constants`: the trace is
    rotation invariant) and the reduced right-hand side ``E^T R axial(R^T C_pa)`` (the translation
    drops out), so the angular step in ``xi`` is ``omega = R Sc^-1 axial(R^T C_pa)``, the Euler step
    ``E^-1 omega`` (written out) and the translation step ``(a + N t - sum pp + a x omega) / N``,
    ``a = R sum pa``. ``R`` and ``trig``: :func:`euler_zyx_R_floats` at ``x``.
    """
    N, S1, Sp, Si, C = constants
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    ca, sa, cb, sb = trig
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = C
    # axial(Z) of Z = R^T C: (Z12 - Z21, Z20 - Z02, Z01 - Z10)
    z0 = (r01 * c02 + r11 * c12 + r21 * c22) - (r02 * c01 + r12 * c11 + r22 * c21)
    z1 = (r02 * c00 + r12 * c10 + r22 * c20) - (r00 * c02 + r10 * c12 + r20 * c22)
    z2 = (r00 * c01 + r10 * c11 + r20 * c21) - (r01 * c00 + r11 * c10 + r21 * c20)
    (i00, i01, i02), (i10, i11, i12), (i20, i21, i22) = Si
    y0 = i00 * z0 + i01 * z1 + i02 * z2
    y1 = i10 * z0 + i11 * z1 + i12 * z2
    y2 = i20 * z0 + i21 * z1 + i22 * z2
    o0 = r00 * y0 + r01 * y1 + r02 * y2
    o1 = r10 * y0 + r11 * y1 + r12 * y2
    o2 = r20 * y0 + r21 * y1 + r22 * y2
    s0, s1, s2 = S1
    a0 = r00 * s0 + r01 * s1 + r02 * s2
    a1 = r10 * s0 + r11 * s1 + r12 * s2
    a2 = r20 * s0 + r21 * s1 + r22 * s2
    d_psi = (ca * o0 + sa * o1) / cb
    b = beta / N
    return [b * (a0 + N * x[0] - Sp[0] + a1 * o2 - a2 * o1), b * (a1 + N * x[1] - Sp[1] + a2 * o0 - a0 * o2),
            b * (a2 + N * x[2] - Sp[2] + a0 * o1 - a1 * o0), beta * (o2 + sb * d_psi), beta * (ca * o1 - sa * o0),
            beta * d_psi]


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
    equations (:func:`unit_weight_covariance`, the weighted ML's
    :func:`~pipeline.estimation.ml_solver.ml_terms`) are sums of ``J_i^T W_i J_i`` with
    this ``J_i``, written out.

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
    H = _information(q, w)
    n_eff = np.count_nonzero(w > 0, axis=-1)
    sigma2 = (w * (r * r).sum(-1)).sum(-1) / (3 * n_eff - 6)
    with np.errstate(all="ignore"):
        cov = _sym(np.asarray(sigma2)[..., None, None] * np.linalg.inv(H))
    return cov, sigma2, H


def _information(q: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """``sum_n w_n K_n^T K_n`` (..., 6, 6) with ``K_n = [-I, skew(q_n)]`` of (..., N, 3) points ``q``
    (:func:`unit_weight_covariance`'s ``H``): ``[[sum w I, -skew(sum w q)], [skew(sum w q), tr(Q) I - Q]]``,
    ``Q = sum w q q^T``."""
    wq = q if w is None else w[..., None] * q
    sq = wq.sum(-2)
    qq = np.swapaxes(wq, -1, -2) @ q
    H = np.empty(q.shape[:-2] + (6, 6))
    H[..., :3, :3] = (q.shape[-2] if w is None else w.sum(-1)[..., None, None]) * np.eye(3)
    S = skew(sq)
    H[..., :3, 3:] = -S
    H[..., 3:, :3] = S
    H[..., 3:, 3:] = np.trace(qq, axis1=-2, axis2=-1)[..., None, None] * np.eye(3) - qq
    return H


def _as_covs(C, n: int, name: str) -> np.ndarray:
    if C is None:
        return np.zeros((n, 3, 3))
    C = np.asarray(C, dtype=float)
    if C.shape == (3, 3):
        C = np.broadcast_to(C, (n, 3, 3))
    if C.shape != (n, 3, 3):
        raise ValueError(f"{name} must have shape ({n}, 3, 3) or (3, 3) (mm^2), got {C.shape}")
    if not np.isfinite(C).all():
        raise ValueError(f"{name} contains NaN or infinity")
    if np.array_equal(C, np.swapaxes(C, 1, 2)):  # symmetric as given (the usual case): a copy, as below
        return np.array(C)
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


def whitened_residuals_and_jacobian(T_planned_actual, p_planned, p_actual, L, cov_actual=None) -> tuple[np.ndarray, np.ndarray]:
    """Whitened residuals and their Jacobian w.r.t. the left perturbation (a least-squares solver's form).

    ``e_i = L_i^-1 r_i`` with ``r_i = p_planned_i - T p_actual_i`` and ``L_i``
    the lower Cholesky factor of the residual covariance
    ``S_i = cov_planned_i + R cov_actual_i R^T``; ``0.5 |e|^2`` is the weighted
    estimator's Gaussian cost (:func:`ml_terms`) when ``L`` is that of ``S(R)``
    at this ``T``.

    Without ``cov_actual``, ``L`` is held (frozen): ``A_i = L_i^-1 d r_i/d xi``
    (see :func:`residual_jacobian_xi`), whose normal equations are the
    Gauss-Newton matrix of :func:`ml_terms` (``sum A^T A = sum J^T S^-1 J``).
    With ``cov_actual`` (the ``(N, 3, 3)`` of ``S``), ``A`` is the exact
    Jacobian of ``e`` with ``L = chol(S(R))`` inside: for the rotation
    direction ``k``, ``dS_k = skew(e_k) C' - C' skew(e_k)`` (``C' = R cov_actual R^T``)
    moves the factor by ``dL_k = L Phi(L^-1 dS_k L^-T)`` (``Phi``: the lower
    triangle, half the diagonal), so ``d e / d omega_k = L^-1 d r/d omega_k
    - Phi(L^-1 dS_k L^-T) e``; then ``A^T e`` is the exact gradient of
    :func:`ml_terms`.

    Parameters
    ----------
    T_planned_actual : (4, 4) float
    p_planned, p_actual : (N, 3) float, mm
    L : (N, 3, 3) float
        Lower Cholesky factors of ``S_i`` (mm) at ``T_planned_actual``.
    cov_actual : (N, 3, 3) float, mm^2, optional
        For the exact Jacobian.

    Returns
    -------
    e : (N, 3) float, dimensionless
    A : (N, 3, 6) float, per mm / per rad
    """
    r = np.asarray(p_planned, dtype=float) - apply_T(T_planned_actual, p_actual)
    J = residual_jacobian_xi(T_planned_actual, p_actual)
    e = np.linalg.solve(L, r[..., None])[..., 0]
    A = np.linalg.solve(L, J)
    if cov_actual is not None:
        R = np.asarray(T_planned_actual, dtype=float)[:3, :3]
        Cr = R @ np.asarray(cov_actual, dtype=float) @ R.T
        Li = np.linalg.inv(L)
        low = np.tril(np.ones((3, 3))) - 0.5 * np.eye(3)
        for k in range(3):
            E = skew(np.eye(3)[k])
            X = Li @ (E @ Cr - Cr @ E) @ np.swapaxes(Li, -1, -2)
            A[..., 3 + k] -= ((X * low) @ e[..., None])[..., 0]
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


def _apply_step(R: np.ndarray, t: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``exp_se3(delta) @ T`` on rotation and translation parts, (M, ...) batched."""
    Rd = exp_so3(delta[0, 3:])[None] if delta.shape[0] == 1 else exp_so3(delta[..., 3:])  # one: Python floats
    return Rd @ R, (Rd @ t[..., None])[..., 0] + delta[..., :3]


#: ``K^T C K`` with ``K = [-I, skew(q)]`` in the moments of ``C`` over ``z = (1, q)``: column ``a`` of
#: ``skew(q)`` is ``s q_e`` in row ``i`` for the ``(i, e, s)`` of ``_SKEW_COLUMNS[a]``.
_SKEW_COLUMNS = (((1, 2, 1.0), (2, 1, -1.0)), ((2, 0, 1.0), (0, 2, -1.0)), ((0, 1, 1.0), (1, 0, -1.0)))
#: The distinct products ``z_c z_d`` of ``z = (1, q)`` (the moments' columns) and their index.
_Z_PAIRS = ((0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3))
_Z_INDEX = {p: k for k, p in enumerate(_Z_PAIRS)} | {(d, c): k for k, (c, d) in enumerate(_Z_PAIRS)}


def _gather_table(entries) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(9, k) indices ``3 i + j`` of ``C_ij``, indices of ``z_c z_d`` and signs of the moments that make each
    entry of a 3x3 block."""
    a = np.array(entries, dtype=float)
    return a[..., 0].astype(int), a[..., 1].astype(int), a[..., 2]


#: Index tables of :func:`_information_from_moments`: (``3 i + j`` of ``C_ij``, ``z_c z_d``, sign)
#: for the top-right block ``-C skew(q)`` (2 terms an entry) and the bottom-right ``skew(q)^T C skew(q)`` (4).
_TR_IJ, _TR_Z, _TR_SIGN = _gather_table(
    [[(3 * i + j, _Z_INDEX[(0, 1 + e)], -s) for j, e, s in _SKEW_COLUMNS[b]] for i in range(3) for b in range(3)])
_RR_IJ, _RR_Z, _RR_SIGN = _gather_table(
    [[(3 * i + j, _Z_INDEX[(1 + e, 1 + f)], s * u) for i, e, s in _SKEW_COLUMNS[a] for j, f, u in _SKEW_COLUMNS[b]]
     for a in range(3) for b in range(3)])


def _quadratic_features(qT: np.ndarray) -> np.ndarray:
    """The distinct products of ``z = (1, q)``, (M, 10, N), of (M, 3, N) points (the order of ``_Z_PAIRS``)."""
    M, _, N = qT.shape
    Z = np.empty((M, 10, N))
    Z[:, 0] = 1.0
    Z[:, 1:4] = qT
    for k, (c, d) in enumerate(_Z_PAIRS[4:], start=4):
        np.multiply(qT[:, c - 1], qT[:, d - 1], out=Z[:, k])
    return Z


def _information_from_moments(mom: np.ndarray) -> np.ndarray:
    """``sum_n K_n^T C_n K_n`` (M, 6, 6), ``K_n = [-I, skew(q_n)]``, from the moments (M, 10, 9)
    ``mom[:, k, 3 i + j] = sum_n C_n,ij (z z^T)_k`` of ``z = (1, q)`` (``k`` as in ``_Z_PAIRS``).

    Every block is linear in them: ``sum C``, ``-sum C skew(q)`` and ``sum skew(q)^T C skew(q)``
    are gathered (2 and 4 moments an entry).
    """
    M = len(mom)
    out = np.empty((M, 6, 6))
    out[:, :3, :3] = mom[:, 0].reshape(M, 3, 3)
    tr = (mom[:, _TR_Z, _TR_IJ] * _TR_SIGN).sum(-1).reshape(M, 3, 3)
    out[:, :3, 3:] = tr
    out[:, 3:, :3] = np.swapaxes(tr, 1, 2)
    out[:, 3:, 3:] = (mom[:, _RR_Z, _RR_IJ] * _RR_SIGN).sum(-1).reshape(M, 3, 3)
    return out


#: :func:`_information_from_sums`: the entries of ``H`` (rows, columns) filled from ``h`` (index, sign):
#: ``sum w`` on the translation diagonal, ``-skew(s)`` top right and its transpose (``s = sum w q``), ``-Q``
#: bottom right (whose diagonal then gains ``tr Q``).
_H_SKEW = ((0, 4, 2, 1.0), (0, 5, 1, -1.0), (1, 3, 2, -1.0), (1, 5, 0, 1.0), (2, 3, 1, 1.0), (2, 4, 0, -1.0))
_H_ROWS, _H_COLS, _H_SRC, _H_SIGN = (np.array(a) for a in zip(
    *[(i, i, 0, 1.0) for i in range(3)],
    *[(r, c, 1 + e, s) for r, c, e, s in _H_SKEW],
    *[(c, r, 1 + e, s) for r, c, e, s in _H_SKEW],
    *[(3 + i, 3 + j, _Z_INDEX[(1 + i, 1 + j)], -1.0) for i in range(3) for j in range(3)]))


def _information_from_sums(h: np.ndarray) -> np.ndarray:
    """:func:`_information`'s ``H`` (M, 6, 6) from ``h = sum_n w_n z_n z_n^T`` (M, 10) (``_Z_PAIRS``)."""
    H = np.zeros((len(h), 6, 6))
    H[:, _H_ROWS, _H_COLS] = h[:, _H_SRC] * _H_SIGN
    tr = h[:, 4] + h[:, 7] + h[:, 9]
    for i in (3, 4, 5):
        H[:, i, i] += tr
    return H


#: :func:`inverse_information` inverts batches of at least this many by blocks (fewer: LAPACK's is cheaper).
SPD6_BLOCK_MIN = 64
#: :func:`sandwich_covariance` takes the JIT's compiled pass for at least this many fits (fewer: the same
#: pass built ahead of time, or where it is not built the moments in numpy; no compiler loaded for one
#: estimate).
SANDWICH_COMPILED_MIN = 64


def inverse_information(H: np.ndarray) -> np.ndarray:
    """Inverses of (M, 6, 6) matrices ``sum w K^T K`` (:func:`_information`: the top-left block ``W I``): the
    Schur complement ``P = D - B^T B / W`` of that block by cofactors, then
    ``[[I / W + X B^T / W, X], [X^T, P^-1]]`` with ``X = -B P^-1 / W``; LAPACK for few (:data:`SPD6_BLOCK_MIN`)."""
    if len(H) < SPD6_BLOCK_MIN:
        with np.errstate(all="ignore"):
            return np.linalg.inv(H)
    iW = 1.0 / H[:, 0, 0]
    B = H[:, :3, 3:]
    with np.errstate(all="ignore"):
        Pi = inverse_sym3(H[:, 3:, 3:] - (np.swapaxes(B, 1, 2) @ B) * iW[:, None, None])
        X = (B @ Pi) * -iW[:, None, None]
        out = np.empty(H.shape)
        out[:, :3, :3] = (X @ np.swapaxes(B, 1, 2)) * -iW[:, None, None]
        out[:, [0, 1, 2], [0, 1, 2]] += iW[:, None]
        out[:, :3, 3:] = X
        out[:, 3:, :3] = np.swapaxes(X, 1, 2)
        out[:, 3:, 3:] = Pi
    return out


def sandwich_covariance(R: np.ndarray, t: np.ndarray, pp: np.ndarray, pa: np.ndarray, cp, ca,
                        w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The covariance of a (weighted) least-squares fit under the points' own covariances: a sandwich.

    A fit that minimises ``sum w_n |r_n|^2`` (the closed form, the paper's
    Gauss-Newton) has, to first order, the error ``H^-1 sum w_n J_n^T r_n``
    with ``H = sum w_n J_n^T J_n``; with the residual covariance
    ``S_n = cp_n + R ca_n R^T`` its covariance is::

        H^-1 (sum w_n^2 J_n^T S_n J_n) H^-1

    (``J_n`` of :func:`residual_jacobian_xi` at the estimate). It is the
    honest covariance of an unweighted fit to anisotropic points, where the
    unit-weight ``sigma^2 H^-1`` of :func:`unit_weight_covariance` assumes
    isotropic noise.

    Few fits (fewer than :data:`SANDWICH_COMPILED_MIN`): the compiled pass below as ``make
    install`` built it ahead of time (:func:`pipeline.estimation.ml_aot.aot_sandwich`); where
    it is not built, the meat and ``H`` are linear in the
    moments of ``S`` (and of 1) over ``z = (1, q)``, ``q = R pa + t``: one batched product of
    the points' products with the covariances, the ``ca`` part's moments turned by
    ``R kron R`` (no covariance is rotated point by point), the blocks gathered
    (:func:`_information_from_moments`), and :func:`inverse_information`. Many: one compiled
    pass over each fit's points, with the same inverse
    (:func:`pipeline.estimation.compiled.sandwich_compiled`; the same numbers to rounding,
    tested), ~2x faster than numpy's per-call cost and memory passes allow.

    Parameters
    ----------
    R : (..., 3, 3), t : (..., 3)
        The estimate.
    pp, pa : (..., N, 3) float, mm
    cp, ca : (..., N, 3, 3) float, mm^2, or None (exact)
    w : (..., N) float, optional

    Returns
    -------
    cov : (..., 6, 6) float
        Of ``xi``.
    H : (..., 6, 6) float
        ``sum w J^T J``.
    """
    pp = np.asarray(pp, dtype=float)
    lead, N = pp.shape[:-2], pp.shape[-2]
    M = int(np.prod(lead, dtype=int))
    R = np.asarray(R, dtype=float).reshape(M, 3, 3)
    t = np.asarray(t, dtype=float).reshape(M, 3)
    pa = np.asarray(pa, dtype=float).reshape(M, N, 3)
    w = None if w is None else np.reshape(np.asarray(w, dtype=float), (M, N))

    def flat(C):  # (M, N, 3, 3)
        C = np.asarray(C, dtype=float)
        return (C if C.shape == lead + (N, 3, 3) else np.broadcast_to(C, lead + (N, 3, 3))).reshape(M, N, 3, 3)

    if M >= SANDWICH_COMPILED_MIN:  # many fits: one compiled pass over each one's points
        from pipeline.estimation.compiled import sandwich_compiled

        cov, H = sandwich_compiled(R, t, pa, None if cp is None else flat(cp), None if ca is None else flat(ca), w)
        return cov.reshape(lead + (6, 6)), H.reshape(lead + (6, 6))
    kernel = aot_sandwich()
    if kernel is not None:  # few: the same pass, built ahead of time
        cov, H = run_sandwich(kernel, R, t, pa, None if cp is None else flat(cp), None if ca is None else flat(ca), w)
        return cov.reshape(lead + (6, 6)), H.reshape(lead + (6, 6))
    Z = _quadratic_features(R @ np.swapaxes(pa, 1, 2) + t[:, :, None])  # z = (1, q), q = R pa + t
    H = _information_from_sums(Z.sum(-1) if w is None else (Z @ w[:, :, None])[..., 0])
    if w is not None:
        Z *= (w * w)[:, None, :]
    mom = np.zeros((M, 10, 9)) if cp is None else Z @ flat(cp).reshape(M, N, 9)
    if ca is not None:  # the moments of R ca R^T: (R kron R) on those of ca
        RR = (R[:, :, None, :, None] * R[:, None, :, None, :]).reshape(M, 9, 9)
        mom += (Z @ flat(ca).reshape(M, N, 9)) @ np.swapaxes(RR, 1, 2)
    Hi = inverse_information(H)
    cov = _sym(Hi @ _information_from_moments(mom) @ Hi)
    return cov.reshape(lead + (6, 6)), H.reshape(lead + (6, 6))
