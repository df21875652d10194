"""The estimators' compiled passes over the points of many problems (numba).

* :func:`ml_terms_compiled`: the weighted maximum likelihood's cost,
  gradient, Gauss-Newton matrix and distances of many problems
  (:func:`pipeline.estimation.ml_solver.ml_terms` of an
  :class:`~pipeline.estimation.ml_solver.MLProblem` that is not ``small``);
* :func:`sandwich_compiled`: the sandwich covariance of many unweighted
  fits
  (:func:`pipeline.estimation.normal_equations.sandwich_covariance`).

Each trial's points are visited once, in order, and everything of a point
(``R pa + t``, ``S = cp + R ca R^T`` and its inverse, ``u = S^-1 r``,
``d^2``, the loss's weight, the gradient's and the matrices' terms) is
computed in registers and summed into the trial's totals: the vectorised
numpy form of the ML terms this replaced made ~300 passes over (N, M) planes
of memory for the same arithmetic, in seven times the time.

The ML terms are that form's operations in its order (the sums run over the
points in order, as numpy sums an array's first axis): the cost, gradient,
matrices and distances are its numbers to 1e-16, and those of the matrix
form of few problems (``_ml_terms_small``) to rounding (tested). The robust
losses are ``_rho``'s (:mod:`pipeline.estimation.normal_equations`), written
per point. Covariances are symmetrised as they are read (``0.5 (C_ij +
C_ji)``, as ``_sym``). The matrices' accumulations are written out term by
term (a loop over a tuple of the terms compiles to indexed loads, twice the time).
Compiled two ways from this one source (:mod:`pipeline.estimation.ml_aot`): both kernels ahead of time
by ``make install`` (``python -m pipeline.estimation.compiled``: the extension module ``_ml_aot``, which
single problems, small batches and few fits use without importing numba), and by numba's JIT on first
use for many problems (cached beside this file: a few seconds once; a later process loads it in
~0.3-0.4 s, numba's import included 0.6 s).
One compiled signature a kernel: the ML terms take C-ordered writable float64
(:func:`as_kernel_array`, once a solve in ``MLProblem``), the sandwich reads
its points and covariances in any layout (views of a larger array in place). Shapes are checked before
the call (the kernels index without bounds checks); numpy's error model (a division by zero gives
inf or NaN, as the numpy forms do).

No randomness; file I/O only in :func:`build`. numba is imported here only (``basecal run``'s estimates
use the ahead-of-time module or the numpy forms and never import it).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from pipeline.estimation.ml_aot import (
    LOSS_CODES,
    SANDWICH_SIGNATURE,
    TERMS_SIGNATURE,
    as_kernel_array,
    run_sandwich,
    run_terms,
)
from pipeline.estimation.ml_aot import source_id as _source_id

__all__ = ["ml_terms_compiled", "ml_terms", "sandwich_compiled", "as_kernel_array", "LOSS_CODES", "build"]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _kernel(R, t, pp, pa, cp, ca, mask, loss, f2, exact, hessian, sandwich, newton,
            cost, g, H, B, d2, pd):  # pragma: no cover  (compiled; its Python form is never run)
    M = pp.shape[0]
    N = pp.shape[1]
    # a trial's sums of H: top-left (6 sym), top-right (9), bottom-right (6 sym); the sandwich's B the same;
    # the Huber curvature's correction (21: the upper triangle of the 6 x 6)
    h = np.empty(21)
    b = np.empty(21)
    cn = np.empty(21)
    for m in range(M):
        r00, r01, r02 = R[m, 0, 0], R[m, 0, 1], R[m, 0, 2]
        r10, r11, r12 = R[m, 1, 0], R[m, 1, 1], R[m, 1, 2]
        r20, r21, r22 = R[m, 2, 0], R[m, 2, 1], R[m, 2, 2]
        t0, t1, t2 = t[m, 0], t[m, 1], t[m, 2]
        ok = True
        csum = 0.0
        g0 = g1 = g2 = g3 = g4 = g5 = 0.0
        h[:] = 0.0
        b[:] = 0.0
        cn[:] = 0.0
        n_lin = 0
        m_sum = 0.0
        for n in range(N):
            x0, x1, x2 = pa[m, n, 0], pa[m, n, 1], pa[m, n, 2]
            # q = R pa + t
            q0 = r00 * x0 + r01 * x1 + r02 * x2 + t0
            q1 = r10 * x0 + r11 * x1 + r12 * x2 + t1
            q2 = r20 * x0 + r21 * x1 + r22 * x2 + t2
            e0 = pp[m, n, 0] - q0
            e1 = pp[m, n, 1] - q1
            e2 = pp[m, n, 2] - q2
            # Ca = R ca R^T (xx, yy, zz, xy, xz, yz)
            k00, k11, k22, k01, k02, k12 = _rotated(R, ca, m, n)
            # S = cp + Ca; W = S^-1 by cofactors, S positive definite by Sylvester's criterion
            sa = cp[m, n, 0, 0] + k00
            se = cp[m, n, 1, 1] + k11
            si = cp[m, n, 2, 2] + k22
            sb = 0.5 * (cp[m, n, 0, 1] + cp[m, n, 1, 0]) + k01
            sc = 0.5 * (cp[m, n, 0, 2] + cp[m, n, 2, 0]) + k02
            sf = 0.5 * (cp[m, n, 1, 2] + cp[m, n, 2, 1]) + k12
            wA = se * si - sf * sf
            wB = sc * sf - sb * si
            wC = sb * sf - sc * se
            wE = sa * si - sc * sc
            wF = sc * sb - sa * sf
            wI = sa * se - sb * sb
            det = sa * wA + sb * wB + sc * wC
            if not (sa > 0.0 and wI > 0.0 and det > 0.0):
                ok = False
                det = np.nan
            idet = 1.0 / det
            w00, w11, w22 = wA * idet, wE * idet, wI * idet
            w01, w02, w12 = wB * idet, wC * idet, wF * idet
            # u = W r, d2 = u . r
            u0 = w00 * e0 + w01 * e1 + w02 * e2
            u1 = w01 * e0 + w11 * e1 + w12 * e2
            u2 = w02 * e0 + w12 * e1 + w22 * e2
            dd = u0 * e0 + u1 * e1 + u2 * e2
            d2[n, m] = dd
            if not math.isfinite(dd):
                ok = False
            # the loss: weight w = mask rho'(d2 / f2), cost terms mask rho  (_weights_and_cost)
            mk = mask[n, m]
            if loss == 0:
                w = mk
                csum += mk * dd
            else:
                z = dd / f2
                if loss == 1:
                    if z > 1.0:
                        sz = math.sqrt(z)
                        rho, drho = 2.0 * sz - 1.0, 1.0 / sz
                    else:
                        rho, drho = z, 1.0
                else:
                    rho, drho = math.log1p(z), 1.0 / (1.0 + z)
                w = drho * mk
                csum += mk * rho
            # the gradient: -sum w u, sum w u x (q + Ca u)  (exact), or u x q
            if exact:
                y0 = q0 + (k00 * u0 + k01 * u1 + k02 * u2)
                y1 = q1 + (k01 * u0 + k11 * u1 + k12 * u2)
                y2 = q2 + (k02 * u0 + k12 * u1 + k22 * u2)
            else:
                y0, y1, y2 = q0, q1, q2
            v0 = u1 * y2 - u2 * y1
            v1 = u2 * y0 - u0 * y2
            v2 = u0 * y1 - u1 * y0
            g0 += w * u0
            g1 += w * u1
            g2 += w * u2
            g3 += w * v0
            g4 += w * v1
            g5 += w * v2
            if hessian:
                _information_terms(h, w00, w11, w22, w01, w02, w12, q0, q1, q2, w)
                if sandwich and loss != 0:
                    _information_terms(b, w00, w11, w22, w01, w02, w12, q0, q1, q2, w * w)
                if newton and loss == 1:
                    m_sum += mk
                    if dd > f2 and mk > 0.0:
                        n_lin += 1
                        c = w / dd
                        s = (-u0, -u1, -u2, v0, v1, v2)
                        k = 0
                        for i in range(6):
                            for j in range(i, 6):
                                cn[k] += (s[i] * c) * s[j]
                                k += 1
        cost[m] = 0.5 * csum if loss == 0 else 0.5 * f2 * csum
        g[m, 0], g[m, 1], g[m, 2] = -g0, -g1, -g2
        g[m, 3], g[m, 4], g[m, 5] = g3, g4, g5
        pd[m] = ok
        if hessian:
            _unpack(h, H, m)
            if sandwich:
                _unpack(b if loss != 0 else h, B, m)
            elif newton and loss == 1 and n_lin > 0 and n_lin * 3 <= m_sum:
                k = 0
                for i in range(6):
                    for j in range(i, 6):
                        H[m, i, j] -= cn[k]
                        if j != i:
                            H[m, j, i] -= cn[k]
                        k += 1


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _rotated(R, C, m, n):  # pragma: no cover
    """``R[m] C[m, n] R[m]^T`` as (xx, yy, zz, xy, xz, yz), ``C`` symmetrised as it is read (``0.5 (C_ij +
    C_ji)`` off the diagonal, as ``_sym``): ``A = R C``, then ``A R^T`` (the vectorised form's order)."""
    r00, r01, r02 = R[m, 0, 0], R[m, 0, 1], R[m, 0, 2]
    r10, r11, r12 = R[m, 1, 0], R[m, 1, 1], R[m, 1, 2]
    r20, r21, r22 = R[m, 2, 0], R[m, 2, 1], R[m, 2, 2]
    c00, c11, c22 = C[m, n, 0, 0], C[m, n, 1, 1], C[m, n, 2, 2]
    c01 = 0.5 * (C[m, n, 0, 1] + C[m, n, 1, 0])
    c02 = 0.5 * (C[m, n, 0, 2] + C[m, n, 2, 0])
    c12 = 0.5 * (C[m, n, 1, 2] + C[m, n, 2, 1])
    a00 = r00 * c00 + r01 * c01 + r02 * c02
    a01 = r00 * c01 + r01 * c11 + r02 * c12
    a02 = r00 * c02 + r01 * c12 + r02 * c22
    a10 = r10 * c00 + r11 * c01 + r12 * c02
    a11 = r10 * c01 + r11 * c11 + r12 * c12
    a12 = r10 * c02 + r11 * c12 + r12 * c22
    a20 = r20 * c00 + r21 * c01 + r22 * c02
    a21 = r20 * c01 + r21 * c11 + r22 * c12
    a22 = r20 * c02 + r21 * c12 + r22 * c22
    return (a00 * r00 + a01 * r01 + a02 * r02, a10 * r10 + a11 * r11 + a12 * r12, a20 * r20 + a21 * r21 + a22 * r22,
            a00 * r10 + a01 * r11 + a02 * r12, a00 * r20 + a01 * r21 + a02 * r22, a10 * r20 + a11 * r21 + a12 * r22)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _information_terms(acc, w00, w11, w22, w01, w02, w12, q0, q1, q2, w):  # pragma: no cover
    """Add a point's ``w K^T W K`` (``K = [-I, skew(q)]``) to ``acc`` (21): top-left xx yy zz xy xz yz,
    top-right row by row, bottom-right xx yy zz xy xz yz, as the vectorised form built them: with
    ``Cw = w W``, ``P = Cw skew(q)`` (row i: ``Cw_i x q``), top-right ``-P``, bottom-right ``-skew(q) P``."""
    c00, c11, c22, c01, c02, c12 = w00 * w, w11 * w, w22 * w, w01 * w, w02 * w, w12 * w
    # P = Cw skew(q): row i is (Cw_i1 q2 - Cw_i2 q1, Cw_i2 q0 - Cw_i0 q2, Cw_i0 q1 - Cw_i1 q0)
    p00, p01, p02 = c01 * q2 - c02 * q1, c02 * q0 - c00 * q2, c00 * q1 - c01 * q0
    p10, p11, p12 = c11 * q2 - c12 * q1, c12 * q0 - c01 * q2, c01 * q1 - c11 * q0
    p20, p21, p22 = c12 * q2 - c22 * q1, c22 * q0 - c02 * q2, c02 * q1 - c12 * q0
    # -skew(q) P, entry (i, j) = -(q_a P_bj - q_b P_aj), a = i + 1, b = i + 2 (mod 3)
    acc[0] += c00
    acc[1] += c11
    acc[2] += c22
    acc[3] += c01
    acc[4] += c02
    acc[5] += c12
    acc[6] += p00
    acc[7] += p01
    acc[8] += p02
    acc[9] += p10
    acc[10] += p11
    acc[11] += p12
    acc[12] += p20
    acc[13] += p21
    acc[14] += p22
    acc[15] += q1 * p20 - q2 * p10
    acc[16] += q2 * p01 - q0 * p21
    acc[17] += q0 * p12 - q1 * p02
    acc[18] += q1 * p21 - q2 * p11
    acc[19] += q1 * p22 - q2 * p12
    acc[20] += q2 * p02 - q0 * p22


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _unpack(acc, H, m):  # pragma: no cover
    """``H[m]`` (6, 6) from the sums of :func:`_information_terms`."""
    H[m, 0, 0], H[m, 1, 1], H[m, 2, 2] = acc[0], acc[1], acc[2]
    H[m, 0, 1] = H[m, 1, 0] = acc[3]
    H[m, 0, 2] = H[m, 2, 0] = acc[4]
    H[m, 1, 2] = H[m, 2, 1] = acc[5]
    for i in range(3):
        for j in range(3):
            H[m, i, 3 + j] = H[m, 3 + j, i] = -acc[6 + 3 * i + j]
    H[m, 3, 3], H[m, 4, 4], H[m, 5, 5] = -acc[15], -acc[16], -acc[17]
    H[m, 3, 4] = H[m, 4, 3] = -acc[18]
    H[m, 3, 5] = H[m, 5, 3] = -acc[19]
    H[m, 4, 5] = H[m, 5, 4] = -acc[20]


def ml_terms(R, t, pp, pa, cp, ca, mask, loss, f2, exact, hessian, sandwich, newton, cost, g, H, B, d2,
             pd):  # pragma: no cover  (compiled ahead of time; its Python form is never run)
    """The kernel as exported ahead of time (:data:`pipeline.estimation.ml_aot.TERMS_SIGNATURE`)."""
    _kernel(R, t, pp, pa, cp, ca, mask, loss, f2, exact, hessian, sandwich, newton, cost, g, H, B, d2, pd)


def ml_terms_compiled(pp, pa, cp, ca, R, t, mask, loss: str, f2: float, exact: bool, newton: bool,
                      hessian: bool, sandwich: bool):
    """:func:`pipeline.estimation.ml_solver.ml_terms` of M problems, one compiled pass (numba's JIT) over
    each one's points (:func:`pipeline.estimation.ml_aot.run_terms`)."""
    return run_terms(_kernel, pp, pa, cp, ca, R, t, mask, loss, f2, exact, newton, hessian, sandwich)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _sandwich_of(H, meat, cov, m, Hi, A, C):  # pragma: no cover
    """``cov[m] = sym(H^-1 meat H^-1)``, ``H[m] = [[W I, B], [B^T, D]]`` inverted by the Schur complement
    of its top-left block, as :func:`pipeline.estimation.normal_equations.inverse_information` does
    (``P = D - B^T B / W``, ``X = -B P^-1 / W``, ``H^-1 = [[I / W - X B^T / W, X], [X^T, P^-1]]``)."""
    iW = 1.0 / H[m, 0, 0]
    for i in range(3):  # P = D - B^T B / W
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += H[m, k, 3 + i] * H[m, k, 3 + j]
            A[i, j] = H[m, 3 + i, 3 + j] - acc * iW
    a, b, c, e, f, i_ = A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2]
    c00, c01, c02 = e * i_ - f * f, c * f - b * i_, b * f - c * e
    idet = 1.0 / (a * c00 + b * c01 + c * c02)
    Hi[3, 3], Hi[3, 4], Hi[3, 5] = c00 * idet, c01 * idet, c02 * idet
    Hi[4, 4], Hi[4, 5], Hi[5, 5] = (a * i_ - c * c) * idet, (c * b - a * f) * idet, (a * e - b * b) * idet
    Hi[4, 3], Hi[5, 3], Hi[5, 4] = Hi[3, 4], Hi[3, 5], Hi[4, 5]
    for i in range(3):  # X = -B P^-1 / W
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += H[m, i, 3 + k] * Hi[3 + k, 3 + j]
            Hi[i, 3 + j] = Hi[3 + j, i] = -acc * iW
    for i in range(3):  # I / W - X B^T / W
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += Hi[i, 3 + k] * H[m, j, 3 + k]
            Hi[i, j] = -acc * iW + (iW if i == j else 0.0)
    for i in range(6):  # C = H^-1 meat, then C H^-1, symmetrised
        for j in range(6):
            acc = 0.0
            for k in range(6):
                acc += Hi[i, k] * meat[m, k, j]
            C[i, j] = acc
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for k in range(6):
                acc += C[i, k] * Hi[k, j]
            cov[m, i, j] = acc
    for i in range(6):
        for j in range(i + 1, 6):
            cov[m, i, j] = cov[m, j, i] = 0.5 * (cov[m, i, j] + cov[m, j, i])


def _sandwich_pass(R, t, pa, cp, ca, w, has_cp, has_ca, has_w, H, meat, cov):  # pragma: no cover
    """The sandwich of M fits (compiled by :func:`_sandwich_kernel`, and ahead of time by :func:`build`)."""
    M = pa.shape[0]
    N = pa.shape[1]
    b = np.empty(21)
    b2 = np.empty(21)
    Hi, A, C = np.empty((6, 6)), np.empty((3, 3)), np.empty((6, 6))
    Ta = np.empty((1, 6, 6))
    for m in range(M):
        r00, r01, r02 = R[m, 0, 0], R[m, 0, 1], R[m, 0, 2]
        r10, r11, r12 = R[m, 1, 0], R[m, 1, 1], R[m, 1, 2]
        r20, r21, r22 = R[m, 2, 0], R[m, 2, 1], R[m, 2, 2]
        t0, t1, t2 = t[m, 0], t[m, 1], t[m, 2]
        # the ca part in the actual frame: K^T R ca R^T K = Rb (K'^T ca K') Rb^T, Rb = diag(R, R),
        # K' = [-I, skew(p')], p' = R^T q = pa + R^T t (no covariance rotated point by point)
        u0 = r00 * t0 + r10 * t1 + r20 * t2
        u1 = r01 * t0 + r11 * t1 + r21 * t2
        u2 = r02 * t0 + r12 * t1 + r22 * t2
        b[:] = 0.0
        b2[:] = 0.0
        # H = sum w K^T K from the moments sum w, sum w q, sum w q q^T
        sw = sq0 = sq1 = sq2 = s00 = s11 = s22 = s01 = s02 = s12 = 0.0
        for n in range(N):
            x0, x1, x2 = pa[m, n, 0], pa[m, n, 1], pa[m, n, 2]
            q0 = r00 * x0 + r01 * x1 + r02 * x2 + t0
            q1 = r10 * x0 + r11 * x1 + r12 * x2 + t1
            q2 = r20 * x0 + r21 * x1 + r22 * x2 + t2
            wn = w[m, n] if has_w else 1.0
            sw += wn
            wq0, wq1, wq2 = wn * q0, wn * q1, wn * q2
            sq0 += wq0
            sq1 += wq1
            sq2 += wq2
            s00 += wq0 * q0
            s11 += wq1 * q1
            s22 += wq2 * q2
            s01 += wq0 * q1
            s02 += wq0 * q2
            s12 += wq1 * q2
            w2 = wn * wn
            if has_cp:  # (covariances symmetrised as they are read)
                _information_terms(b, cp[m, n, 0, 0], cp[m, n, 1, 1], cp[m, n, 2, 2],
                                   0.5 * (cp[m, n, 0, 1] + cp[m, n, 1, 0]), 0.5 * (cp[m, n, 0, 2] + cp[m, n, 2, 0]),
                                   0.5 * (cp[m, n, 1, 2] + cp[m, n, 2, 1]), q0, q1, q2, w2)
            if has_ca:
                _information_terms(b2, ca[m, n, 0, 0], ca[m, n, 1, 1], ca[m, n, 2, 2],
                                   0.5 * (ca[m, n, 0, 1] + ca[m, n, 1, 0]), 0.5 * (ca[m, n, 0, 2] + ca[m, n, 2, 0]),
                                   0.5 * (ca[m, n, 1, 2] + ca[m, n, 2, 1]), x0 + u0, x1 + u1, x2 + u2, w2)
        _unpack(b, meat, m)
        if has_ca:  # meat += Rb T Rb^T, block by block (R T_ij R^T)
            _unpack(b2, Ta, 0)
            for bi in range(2):
                for bj in range(2):
                    for i in range(3):
                        for j in range(3):
                            acc = 0.0
                            for k in range(3):
                                for l in range(3):
                                    acc += R[m, i, k] * Ta[0, 3 * bi + k, 3 * bj + l] * R[m, j, l]
                            meat[m, 3 * bi + i, 3 * bj + j] += acc
        # K^T K = [[I, -skew(q)], [-skew(q)^T, |q|^2 I - q q^T]] (K = [-I, skew(q)]), summed with w
        for i in range(6):
            for j in range(6):
                H[m, i, j] = 0.0
        H[m, 0, 0] = H[m, 1, 1] = H[m, 2, 2] = sw
        H[m, 0, 4] = H[m, 4, 0] = sq2  # top right: -skew(sum w q)
        H[m, 0, 5] = H[m, 5, 0] = -sq1
        H[m, 1, 3] = H[m, 3, 1] = -sq2
        H[m, 1, 5] = H[m, 5, 1] = sq0
        H[m, 2, 3] = H[m, 3, 2] = sq1
        H[m, 2, 4] = H[m, 4, 2] = -sq0
        tr = s00 + s11 + s22
        H[m, 3, 3], H[m, 4, 4], H[m, 5, 5] = tr - s00, tr - s11, tr - s22
        H[m, 3, 4] = H[m, 4, 3] = -s01
        H[m, 3, 5] = H[m, 5, 3] = -s02
        H[m, 4, 5] = H[m, 5, 4] = -s12
        _sandwich_of(H, meat, cov, m, Hi, A, C)


_SANDWICH_KERNEL = None


def _sandwich_kernel():
    """:func:`_sandwich_pass` compiled for :data:`~pipeline.estimation.ml_aot.SANDWICH_SIGNATURE` at its first
    use (cached on disk)."""
    global _SANDWICH_KERNEL
    if _SANDWICH_KERNEL is None:
        _SANDWICH_KERNEL = numba.njit(SANDWICH_SIGNATURE, cache=True, nogil=True, error_model="numpy")(_sandwich_pass)
    return _SANDWICH_KERNEL


#: :func:`_sandwich_pass` as the ahead-of-time build compiles it in (through a dispatcher, so that it keeps
#: numpy's error model: pycc compiles an exported Python function itself under Python's, where a division by
#: zero raises); not cached (only :func:`build` compiles it).
_sandwich_numpy = numba.njit(nogil=True, error_model="numpy")(_sandwich_pass)


def sandwich(R, t, pa, cp, ca, w, has_cp, has_ca, has_w, H, meat, cov):  # pragma: no cover  (compiled ahead of time)
    """The sandwich pass as exported ahead of time (:data:`pipeline.estimation.ml_aot.SANDWICH_SIGNATURE`)."""
    _sandwich_numpy(R, t, pa, cp, ca, w, has_cp, has_ca, has_w, H, meat, cov)


def sandwich_compiled(R, t, pa, cp, ca, w):
    """:func:`pipeline.estimation.normal_equations.sandwich_covariance` of many fits: one compiled pass
    (numba's JIT) over each one's points (:func:`pipeline.estimation.ml_aot.run_sandwich`)."""
    return run_sandwich(_sandwich_kernel(), R, t, pa, cp, ca, w)


def build(output_dir=None) -> str:
    """Compile :func:`ml_terms` and the sandwich pass ahead of time into the extension module ``_ml_aot`` (beside this file, or in
    ``output_dir``) with the sources' id (:func:`pipeline.estimation.ml_aot.source_id`,
    :func:`pipeline.aot.build`); returns the folder. Needs a C compiler."""
    import os

    from pipeline.aot import build as build_module

    return build_module("_ml_aot", {"ml_terms": (TERMS_SIGNATURE, ml_terms),
                                    "sandwich": (SANDWICH_SIGNATURE, sandwich)}, _source_id(),
                        output_dir if output_dir is not None else os.path.dirname(os.path.abspath(__file__)))


if __name__ == "__main__":
    import sys

    print(build(sys.argv[1] if len(sys.argv) > 1 else None))
