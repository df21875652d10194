"""The limb fit's compiled Levenberg-Marquardt loop (numba; see :mod:`pipeline.vision.limb`).

:func:`limb_fit` is :func:`pipeline.vision.limb._limb_fit`'s work for one
limb model: at every step, for each pixel near the edge, its distance to the
conic and that distance's derivatives, the trapezoid sums of the tabulated
unit-blurred bases at the pixel's four corners, the model's rows and their
derivatives, then the normal equations, damped and solved. A pixel's
quantities stay in registers; numpy's form of the same arithmetic made some
300 calls a step on arrays of ~500 pixels, and was bound by their overhead.

The arithmetic is the numpy form's, operation by operation, but for the sums
(the Gram matrices are summed over the pixels in order, not by BLAS) and the
solves (Cholesky, with a pseudo-inverse where the matrix is not positive
definite, where numpy solved by LU with an SVD least-squares fallback): the
same fits to rounding (measured on the demo and a 2 x 50-frame folder, 136
images, before the numpy form was removed: areas within 5e-11 relative,
centres 2e-13, blur 3e-7, area sigmas 9e-10, the same images rejected).
Numpy's error model: a division by zero gives
inf or NaN, which the caller refuses.

Compiled two ways from this one source:

* ahead of time (``python -m pipeline.vision.limb_kernel``, run by ``make
  install``): an extension module ``_limb_aot`` beside this file that imports
  in under a millisecond and without numba, which is what keeps ``basecal
  run``'s start-up free of numba's ~0.5 s import;
* at the first use, by numba's JIT (cached on disk; :func:`jit_limb_fit`),
  where that module is missing or was built from other sources
  (:func:`pipeline.vision.limb._kernel` checks :func:`source_id`).

No randomness; file I/O only in :func:`build` and in :func:`jit_limb_fit`'s cache stamp.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from pipeline.vision.limb_basis import (
    _P_EXP,
    _SIG_MIN,
    _TAB_DU,
    _TAB_DU2,
    _TAB_NM,
    _TAB_U0,
    _TAB_U1,
    _TAB_UM,
    _VAR_PIX,
    _asymptotic_terms,
    kernel_source_id,
)

__all__ = ["limb_fit", "jit_limb_fit", "source_id", "build", "SIGNATURE", "OUT_HEAD"]

#: The exported signature: (X, Y, z, H, E, inv_area, tab, q0, sig0, nb, jrow, hrow, n_iter) -> out.
SIGNATURE = ("f8[::1](f8[::1], f8[::1], f8[::1], f8[:, ::1], f8[:, ::1], f8[::1], f8[:, ::1], "
             "f8[::1], f8, i8, i8[::1], i8[::1], i8)")
#: The output's head: q (5), sigma, cost, dof, var_area, status, steps; then the linear coefficients.
OUT_HEAD = 11

_LIM = _TAB_U1 - 2.0 * _TAB_DU2  # beyond it: the asymptotic series
_INV_DU = 1.0 / _TAB_DU
_INV_DU2 = 1.0 / _TAB_DU2

_asym = numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")(_asymptotic_terms)

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")
# the table lookup: inlined into the pixel loop (four calls a pixel; ~12 % of a step saved)
_jit_inline = numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
# the sums over the pixels: in any order (vectorised), the one liberty taken with the arithmetic
_jit_sum = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "nsz"})


def source_id() -> int:
    """The id of this kernel's source and constants (what an ahead-of-time build was made from)."""
    return kernel_source_id()


@_jit_inline
def _lookup(tab, u, nb, g2, g1):  # pragma: no cover  (compiled)
    """G2_j(u) into g2[j], G1_j(u) into g1[j], j < nb: the table's linear interpolation (or the series)."""
    if u > _LIM:
        a = _asym(u)
        for j in range(nb):
            g2[j] = a[j]
            g1[j] = a[3 + j]
        return
    x = (u - _TAB_U0) * _INV_DU
    if x > _TAB_NM:
        x = _TAB_NM + (u - _TAB_UM) * _INV_DU2
    top = tab.shape[0] - 2.0
    if x > top:
        x = top
    elif not x >= 0.0:  # (NaN too: an index in the table whatever u is)
        x = 0.0
    i = int(x)
    f = x - i
    row = tab[i]
    for j in range(nb):
        g2[j] = row[j] + f * row[6 + j]
        g1[j] = row[3 + j] + f * row[9 + j]


@_jit
def _evaluate(X, Y, H, E, inv_area, tab, q, sig, nb, jrow, hrow, Bt, Dd, Ds, dd):  # pragma: no cover
    """The model's rows Bt (m, N), their derivatives with respect to the edge distance (Dd) and to sigma
    (Ds), and the distance's derivatives with respect to q (dd, (5, N)), at (q, sigma); returns the mean
    radius (the numpy form's ``_limb_eval``, which this replaced)."""
    n_px = X.shape[0]
    nt = jrow.shape[0]
    q0, q1, q2, q3, q4 = q[0], q[1], q[2], q[3], q[4]
    rm = (q2 * q4 - q3 * q3) ** -0.25
    shift = (sig * sig + _VAR_PIX) / (2.0 * rm)
    isig = 1.0 / sig
    sp = np.empty(3)  # sigma^(p_j + 1)
    pe = np.empty(3)  # p_j + 2
    for j in range(nb):
        sp[j] = sig ** (_P_EXP[j] + 1.0)
        pe[j] = _P_EXP[j] + 2.0
    g2 = np.empty(3)
    g1 = np.empty(3)
    s2 = np.empty(3)
    s1 = np.empty(3)
    su = np.empty(3)
    V = np.empty(3)
    VD = np.empty(3)
    VS = np.empty(3)
    for n in range(n_px):
        x = X[n] - q0
        y = Y[n] - q1
        gx = q2 * x + q3 * y
        gy = q3 * x + q4 * y
        rho = x * gx + y * gy
        if rho < 1e-12:
            rho = 1e-12
        rho = math.sqrt(rho)
        gn = math.sqrt(gx * gx + gy * gy) + 1e-12
        d = (1.0 - rho) * rho / gn
        r2 = 2.0 * rho
        f1 = (1.0 - r2) / (r2 * gn)
        f2 = d / (gn * gn)
        a2 = 2.0 * f1
        dd[0, n] = (gx * q2 + gy * q3) * f2 - a2 * gx
        dd[1, n] = (gx * q3 + gy * q4) * f2 - a2 * gy
        dd[2, n] = (f1 * x - f2 * gx) * x
        dd[3, n] = (a2 * x) * y - (gx * y + gy * x) * f2
        dd[4, n] = (f1 * y - f2 * gy) * y
        dp = d - shift
        # the pixel's trapezoid: corners + - - + of G2 (value), G1 (its derivative) and G1 u
        for c in range(4):
            u = (dp + E[c, n]) * isig
            _lookup(tab, u, nb, g2, g1)
            if c == 0:
                for j in range(nb):
                    s2[j] = g2[j]
                    s1[j] = g1[j]
                    su[j] = g1[j] * u
            elif c == 3:
                for j in range(nb):
                    s2[j] += g2[j]
                    s1[j] += g1[j]
                    su[j] += g1[j] * u
            else:
                for j in range(nb):
                    s2[j] -= g2[j]
                    s1[j] -= g1[j]
                    su[j] -= g1[j] * u
        ia = inv_area[n]
        for j in range(nb):
            cj = sp[j] * ia
            V[j] = (cj * sig) * s2[j]
            VD[j] = cj * s1[j]
            VS[j] = cj * (pe[j] * s2[j] - su[j])
        if nb > 1:  # sqrt(d) (1 - d / 2R)^(1/2): a sphere's cos(theta) near and away from the rim
            fac = 1.0 - max(d, 0.0) / (2.0 * rm)
            fac = math.sqrt(min(max(fac, 1e-6), 1.0))
            w = 0.25 / (rm * fac) if d > 0 else 0.0
            VD[1] = VD[1] * fac - w * V[1]
            V[1] *= fac
            VS[1] *= fac
        for k in range(nt):
            hk = H[hrow[k], n]
            jk = jrow[k]
            Bt[k, n] = hk * V[jk]
            Dd[k, n] = hk * VD[jk]
            Ds[k, n] = hk * VS[jk]
        for k in range(3):  # the background: a constant and a gradient (no derivatives)
            Bt[nt + k, n] = H[k, n]
            Dd[nt + k, n] = 0.0
            Ds[nt + k, n] = 0.0
    return rm


@_jit_sum
def _dot(a, b):  # pragma: no cover
    s = 0.0
    for n in range(a.shape[0]):
        s += a[n] * b[n]
    return s


@_jit
def _gram(Jt, top, A):  # pragma: no cover
    """A[a, b] = sum_n Jt[a, n] Jt[b, n] for the rows a < ``top`` and every b (A symmetric: the rest of
    A, rows and columns from ``top`` on, is left as it is)."""
    m = Jt.shape[0]
    for a in range(top):
        for b in range(a, m):
            s = _dot(Jt[a], Jt[b])
            A[a, b] = s
            A[b, a] = s


@_jit
def _cholesky_solve(A, b, idx, x):  # pragma: no cover
    """Solve A[idx, idx] x = b[idx] by Cholesky into x (len(idx)); False where A is not positive definite."""
    k = idx.shape[0]
    L = np.zeros((k, k))
    for i in range(k):
        for j in range(i + 1):
            s = A[idx[i], idx[j]]
            for p in range(j):
                s -= L[i, p] * L[j, p]
            if i == j:
                if not s > 0.0:  # (NaN too)
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    y = np.empty(k)
    for i in range(k):
        s = b[idx[i]]
        for p in range(i):
            s -= L[i, p] * y[p]
        y[i] = s / L[i, i]
    for i in range(k - 1, -1, -1):
        s = y[i]
        for p in range(i + 1, k):
            s -= L[p, i] * x[p]
        x[i] = s / L[i, i]
    return True


@_jit
def _pinv_solve(A, b, idx, x):  # pragma: no cover
    """x = pinv(A[idx, idx]) b[idx] by Jacobi's eigenvalue method (the symmetric matrix's least-squares,
    minimum-norm solution, as numpy's lstsq; singular values under 1e-15 of the largest dropped)."""
    k = idx.shape[0]
    a = np.empty((k, k))
    v = np.zeros((k, k))
    for i in range(k):
        v[i, i] = 1.0
        for j in range(k):
            a[i, j] = 0.5 * (A[idx[i], idx[j]] + A[idx[j], idx[i]])
    for _sweep in range(60):
        off = 0.0
        for i in range(k):
            for j in range(i + 1, k):
                off += a[i, j] * a[i, j]
        if not off > 1e-300:
            break
        for p in range(k):
            for r in range(p + 1, k):
                if a[p, r] == 0.0:
                    continue
                th = (a[r, r] - a[p, p]) / (2.0 * a[p, r])
                t = (1.0 if th >= 0 else -1.0) / (abs(th) + math.sqrt(th * th + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for i in range(k):
                    aip, air = a[i, p], a[i, r]
                    a[i, p] = c * aip - s * air
                    a[i, r] = s * aip + c * air
                for i in range(k):
                    api, ari = a[p, i], a[r, i]
                    a[p, i] = c * api - s * ari
                    a[r, i] = s * api + c * ari
                for i in range(k):
                    vip, vir = v[i, p], v[i, r]
                    v[i, p] = c * vip - s * vir
                    v[i, r] = s * vip + c * vir
    big = 0.0
    for i in range(k):
        big = max(big, abs(a[i, i]))
    for i in range(k):
        x[i] = 0.0
    for e in range(k):
        lam = a[e, e]
        if not abs(lam) > 1e-15 * big:
            continue
        s = 0.0
        for i in range(k):
            s += v[i, e] * b[idx[i]]
        s /= lam
        for i in range(k):
            x[i] += s * v[i, e]


@_jit
def _solve(A, b, idx, x):  # pragma: no cover
    if not _cholesky_solve(A, b, idx, x):
        _pinv_solve(A, b, idx, x)


@_jit
def _linear(Bt, z, G, gb, all_m, coef, res):  # pragma: no cover
    """The linear coefficients at fixed geometry (least squares of z on the rows Bt, its Gram matrix into G),
    their residual into res; returns the cost."""
    m = Bt.shape[0]
    n_px = Bt.shape[1]
    _gram(Bt, m, G)
    for a in range(m):
        gb[a] = _dot(Bt[a], z)
    _solve(G, gb, all_m, coef)
    cost = 0.0
    for n in range(n_px):
        s = 0.0
        for a in range(m):
            s += coef[a] * Bt[a, n]
        r = z[n] - s
        res[n] = r
        cost += r * r
    return cost


@_jit
def _fit(X, Y, z, H, E, inv_area, tab, q0, sig0, nb, jrow, hrow, n_iter):  # pragma: no cover
    n_px = X.shape[0]
    m = jrow.shape[0] + 3  # linear rows: the shading terms and the background's three
    npar = 6 + m
    out = np.full(OUT_HEAD + m, np.nan)
    # the state, and a trial's
    q = q0.copy()
    sig = max(_SIG_MIN, sig0)
    Bt, Dd, Ds, dd = np.empty((m, n_px)), np.empty((m, n_px)), np.empty((m, n_px)), np.empty((5, n_px))
    Btn, Ddn, Dsn, ddn = np.empty((m, n_px)), np.empty((m, n_px)), np.empty((m, n_px)), np.empty((5, n_px))
    res, rn = np.empty(n_px), np.empty(n_px)
    G, Gn, gb = np.empty((m, m)), np.empty((m, m)), np.empty(m)
    coef, cn = np.empty(m), np.empty(m)
    all_m = np.arange(m)
    rm = _evaluate(X, Y, H, E, inv_area, tab, q, sig, nb, jrow, hrow, Bt, Dd, Ds, dd)
    cost = _linear(Bt, z, G, gb, all_m, coef, res)
    lam = 1e-3
    Jt = np.empty((npar, n_px))
    A, Al = np.empty((npar, npar)), np.empty((npar, npar))
    gvec, stp = np.empty(npar), np.empty(npar)
    dg = np.empty(npar)
    all_p = np.arange(npar)
    keep = np.concatenate((np.arange(5), np.arange(6, npar)))
    sub = np.empty(npar - 1)
    qn = np.empty(5)
    built = False
    steps = 0
    for _it in range(n_iter):
        built = True
        for n in range(n_px):
            dm = 0.0
            ds = 0.0
            for a in range(m):
                dm += coef[a] * Dd[a, n]
                ds += coef[a] * Ds[a, n]
            for k in range(5):
                Jt[k, n] = dd[k, n] * dm
            Jt[5, n] = (ds - dm * (sig / rm)) * (0.5 / sig)
            for a in range(m):
                Jt[6 + a, n] = Bt[a, n]
        # the Gauss-Newton matrix: its linear rows' block is the linear solve's Gram matrix
        for a in range(m):
            for b in range(m):
                A[6 + a, 6 + b] = G[a, b]
        _gram(Jt, 6, A)
        tr = 0.0
        for a in range(npar):
            gvec[a] = _dot(Jt[a], res)
            tr += A[a, a]
        for a in range(npar):
            dg[a] = A[a, a] + 1e-12 * (tr + 1.0)
        moved = -1.0
        for _try in range(6):
            for a in range(npar):
                for b in range(npar):
                    Al[a, b] = A[a, b]
                Al[a, a] += lam * dg[a]
            _solve(Al, gvec, all_p, stp)
            v = sig * sig
            if v + stp[5] < _SIG_MIN * _SIG_MIN:  # on the bound: a step with sigma held there
                _solve(Al, gvec, keep, sub)
                for a in range(npar - 1):
                    stp[keep[a]] = sub[a]
                stp[5] = _SIG_MIN * _SIG_MIN - v
            for k in range(5):
                qn[k] = q[k] + stp[k]
            sn = math.sqrt(min(36.0, max(_SIG_MIN * _SIG_MIN, v + stp[5])))
            if not (qn[2] > 0 and qn[4] > 0 and qn[2] * qn[4] > qn[3] * qn[3]):
                lam *= 10.0
                continue
            rmn = _evaluate(X, Y, H, E, inv_area, tab, qn, sn, nb, jrow, hrow, Btn, Ddn, Dsn, ddn)
            costn = _linear(Btn, z, Gn, gb, all_m, cn, rn)
            if costn <= cost:
                # the largest move of the edge (px): of the centre, or of a radius
                moved = max(abs(stp[0]), abs(stp[1]),
                            0.5 * max(abs(stp[2]), abs(stp[3]), abs(stp[4])) * rm**3)
                q[:] = qn
                sig, cost, rm = sn, costn, rmn
                coef, cn = cn, coef
                res, rn = rn, res
                Bt, Btn = Btn, Bt
                Dd, Ddn = Ddn, Dd
                Ds, Dsn = Dsn, Ds
                dd, ddn = ddn, dd
                G, Gn = Gn, G
                lam = max(lam * 0.1, 1e-7)
                steps += 1
                break
            lam *= 10.0
        if moved < 5e-4:  # (no step taken: -1)
            break
    dof = max(1, n_px - (npar if built else 6))
    var_area = math.inf
    if built:
        # the formal covariance of the conic's m11, m12, m22 (the last step's Gauss-Newton matrix)
        det = q[2] * q[4] - q[3] * q[3]
        area = math.pi / math.sqrt(max(det, 1e-300))
        f = -0.5 * area / det
        gq = np.array([f * q[4], f * (-2.0 * q[3]), f * q[2]])
        rhs = np.zeros(npar)
        col = np.empty(npar)
        ok = True
        var = 0.0
        for k in range(3):
            rhs[:] = 0.0
            rhs[2 + k] = 1.0
            if not _cholesky_solve(A, rhs, all_p, col):
                ok = False
                break
            for l2 in range(3):
                var += gq[k] * col[2 + l2] * gq[l2]
        if ok:
            var_area = var * (cost / dof)
    for k in range(5):
        out[k] = q[k]
    out[5] = sig
    out[6] = cost
    out[7] = dof
    out[8] = var_area
    out[9] = 0.0
    out[10] = steps
    for a in range(m):
        out[OUT_HEAD + a] = coef[a]
    return out


def limb_fit(X, Y, z, H, E, inv_area, tab, q0, sig0, nb, jrow, hrow, n_iter):  # pragma: no cover
    """One limb model's Levenberg-Marquardt fit (compiled; see the module notes).

    Parameters
    ----------
    X, Y : (N,) float, px
        The pixels' centres (window coordinates).
    z : (N,) float
        Their background-subtracted values.
    H : (5, N) float
        The harmonics 1, cos, sin, cos 2, sin 2 of the pixels' angles about the first conic's centre.
    E : (4, N) float, px
        The offsets of the pixel's trapezoid corners along the normal.
    inv_area : (N,) float, 1/px^2
        1 / (w n) of the pixel's trapezoid.
    tab : (n, 12) float
        The tabulated bases and their steps (:func:`pipeline.vision.limb_basis._limb_table`).
    q0 : (5,) float
        The starting conic (cx, cy, m11, m12, m22).
    sig0 : float, px
        The starting PSF sigma.
    nb : int
        Bases in the model (1: the step; 3: plus the two ramps).
    jrow, hrow : (L,) int
        The shading terms' basis and harmonic indices.
    n_iter : int
        Most steps.

    Returns
    -------
    out : (11 + L + 3,) float
        q (5), sigma, cost, dof, var_area, status (0), steps taken, the linear coefficients.
    """
    return _fit(X, Y, z, H, E, inv_area, tab, q0, sig0, nb, jrow, hrow, n_iter)


def jit_limb_fit():
    """:func:`limb_fit` with its kernel compiled by numba's JIT now (loaded from numba's disk cache, or
    compiled: ~10 s), before any worker forks. numba keys that cache on this file alone, not on what it
    compiles in from :mod:`pipeline.vision.limb_basis`: the cache is flushed where it was written for
    another :func:`source_id` (a stamp beside it)."""
    import os

    sid = str(source_id())
    stamp = os.path.join(_fit._cache.cache_path, "limb_kernel.source-id")
    try:
        with open(stamp) as fh:
            fresh = fh.read() == sid
    except OSError:
        fresh = False
    if not fresh:
        for f in (_asym, _lookup, _evaluate, _dot, _gram, _cholesky_solve, _pinv_solve, _solve, _linear, _fit):
            f._cache.flush()
    _fit.compile(SIGNATURE)
    if not fresh:
        try:
            tmp = f"{stamp}.tmp{os.getpid()}"
            with open(tmp, "w") as fh:
                fh.write(sid)
            os.replace(tmp, stamp)
        except OSError:  # a read-only cache: flushed and recompiled at every process's first fit
            pass
    return limb_fit


def build(output_dir=None) -> str:
    """Compile :func:`limb_fit` ahead of time into the extension module ``_limb_aot`` (beside this file,
    or in ``output_dir``) with its :func:`source_id` (:func:`pipeline.aot.build`), and write the bases'
    table there (:func:`pipeline.vision.limb_basis.write_table`); returns the folder. Needs a C compiler."""
    import os

    from pipeline.aot import build as build_module
    from pipeline.vision.limb_basis import write_table

    write_table(output_dir)  # the bases' table first (read at start-up, scipy-free), compiler or not
    return build_module("_limb_aot", {"limb_fit": (SIGNATURE, limb_fit)}, source_id(),
                        output_dir if output_dir is not None else os.path.dirname(os.path.abspath(__file__)))


if __name__ == "__main__":
    import sys

    print(build(sys.argv[1] if len(sys.argv) > 1 else None))
