"""The edge-based silhouette of a target: radial max-gradient rays and the limb-model fit.

What :func:`pipeline.vision.blobs.extract_blob` measures a target's area and
centre with (its module notes give the method and why): rays from the first
ellipse find the edge (:func:`_ray_edges`), an ellipse through those edge
points starts a Levenberg-Marquardt fit of the blurred, pixel-averaged limb
model to the pixels near the edge (:func:`_limb_fit`), nested models (flat,
shaded, asymmetric shading) chosen by F and t tests (:func:`_edge_silhouette`).
The model's unit-blurred bases are tabulated once (:func:`build_tables`, before
a pool of workers forks, so that they share them).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

_MAD_TO_SIGMA = 1.4826

#
# The limb model (see the module notes) describes each pixel near the edge as
#     background + sum_j c_j(theta) * sigma^p_j F_j((d' + t) / sigma), averaged over the pixel,
# d' the inside-positive distance to the ellipse (less the curvature shift of a blurred
# curved edge), t the offset within the pixel along the normal, and
#     F_j(u) = E[(u + Z)_+^p_j], Z ~ N(0, 1), p = 0 (a step), 1/2 (a square-root ramp), 1 (a ramp):
# the unit-blurred basis.  A pixel's box seen along the normal is a trapezoid, box(w) * box(n),
# so its average of F_j is a second difference of the second antiderivative
#     G2_j(u) = E[(u + Z)_+^(p+2)] / ((p + 1)(p + 2)),   G1_j = G2_j' = E[(u + Z)_+^(p+1)] / (p + 1),
# which are tabulated (fine nodes on [-9, 40], coarse ones on [40, 400], series beyond).

_TAB_U0, _TAB_DU, _TAB_UM = -9.0, 0.004, 40.0  # fine nodes on [-9, 40]
_TAB_DU2, _TAB_U1 = 0.05, 400.0  # coarse nodes on [40, 400] (the functions are smooth there)
_TAB_NM = int(round((_TAB_UM - _TAB_U0) / _TAB_DU))  # index of the node at u = 40
_TAB = None
_P_EXP = (0.0, 0.5, 1.0)
_P_EXP_ARR = np.array(_P_EXP) + 2.0  # p_j + 2
_VAR_PIX = 1.0 / 12.0  # variance of a pixel's box along any direction
_VAR_BILINEAR = 1.0 / 6.0  # mean variance bilinear interpolation adds (the 'gradient' rays)
_SIG_MIN = 0.02  # least PSF sigma of the model, px
_MAX_ORDER = 2  # highest angular harmonic of the shading

# Nested limb models, as (basis j, angular harmonic order) terms; the background (a constant
# and a gradient) is always in.  Flat: a step whose height varies around the rim.  Shaded:
# plus a square-root and a linear ramp inside it (a Lambertian sphere is exactly a step plus
# the sphere's cos(theta)).  Asymmetric: the ramps vary around the rim (light off the axis).
_TERMS_FLAT = ((0, 2),)
_TERMS_SHADED = ((0, 2), (1, 0), (2, 0))
_TERMS_ASYM = ((0, 2), (1, 1), (2, 1))
_SHADING_F = (3.0, 6.0)  # the shaded model's weight rises from 0 to 1 with the F of its terms...
_SHADING_T = (1.5, 3.0)  # ... times that with |t| of its area change ...
_SHADING_F_SURE = (10.0, 20.0)  # ... unless F is so large that the flat model is plainly wrong
_SHADING_F_ASYM = (3.0, 6.0)  # F of the asymmetric terms
_D_IN = (4.0, 3.0, 5.0, 0.7)  # the fit reaches min(max(4 s + 3, 5), 0.7 R) px inside the edge
_MIN_LIMB_PX = 60  # fewer pixels near the edge: no limb fit


def _limb_asymptotic(u: np.ndarray) -> np.ndarray:
    """G2_0, G2_1, G2_2, G1_0, G1_1, G1_2 for u >= 10 (series, 1e-9 relative): shape u.shape + (6,)."""
    u2 = u * u
    r = np.sqrt(u)
    iu2 = 1.0 / u2
    g1_half = (2.0 / 3.0) * u * r * (1.0 + 3.0 / 8.0 * iu2 + 9.0 / 128.0 * iu2 * iu2)
    g2_half = (4.0 / 15.0) * u2 * r * (1.0 + 15.0 / 8.0 * iu2 - 15.0 / 128.0 * iu2 * iu2)
    half = 0.5 * (u2 + 1.0)
    return np.stack([half, g2_half, (u2 * u + 3.0 * u) / 6.0, u, g1_half, half], axis=-1)


def _limb_table() -> dict:
    """Tables (6, n) float64 of G2_0, G2_1, G2_2, G1_0, G1_1, G1_2 on the u nodes and
    (6, n) of their steps to the next node, and the same (2, n) of (G2_0, G1_0) alone,
    keyed by their width (built once, a few ms, 2.5 MB).  Stored a function a row, so
    that a lookup gathers and interpolates along contiguous rows."""
    global _TAB
    if _TAB is None:
        from scipy.special import gamma, ndtr, pbdv

        u = np.concatenate([_TAB_U0 + _TAB_DU * np.arange(_TAB_NM),
                            _TAB_UM + _TAB_DU2 * np.arange(int(round((_TAB_U1 - _TAB_UM) / _TAB_DU2)) + 1)])
        phi = np.exp(-0.5 * u * u) / math.sqrt(2.0 * math.pi)
        Phi = ndtr(u)
        tab = _limb_asymptotic(np.maximum(u, 10.0))
        # p = 0 and 1: closed forms in Phi and phi
        tab[:, 0] = 0.5 * ((u * u + 1.0) * Phi + u * phi)
        tab[:, 3] = u * Phi + phi
        tab[:, 2] = ((u**3 + 3.0 * u) * Phi + (u * u + 2.0) * phi) / 6.0
        tab[:, 5] = tab[:, 0]
        # p = 1/2: E[(u + Z)_+^nu] = Gamma(nu + 1) exp(-u^2 / 4) D_{-nu-1}(-u) / sqrt(2 pi)
        near = u <= 10.0
        un = u[near]
        for col, nu, norm in ((1, 2.5, 3.75), (4, 1.5, 1.5)):
            tab[near, col] = (gamma(nu + 1.0) * np.exp(-un * un / 4.0) * pbdv(-nu - 1.0, -un)[0]
                              / (math.sqrt(2.0 * math.pi) * norm))
        step = np.vstack([tab[1:] - tab[:-1], np.zeros((1, 6))])
        _TAB = {6: (np.ascontiguousarray(tab.T), np.ascontiguousarray(step.T)),
                # the step alone (G2_0, G1_0), for the flat model
                2: (np.ascontiguousarray(tab[:, [0, 3]].T), np.ascontiguousarray(step[:, [0, 3]].T))}
    return _TAB


def build_tables() -> None:
    """Build the edge fit's tables now rather than at the first image (once a process,
    a few ms): a caller that forks workers calls it first, so that they share them."""
    _limb_table()


def _limb_lookup(u: np.ndarray, width: int = 6) -> np.ndarray:
    """G2_0, G2_1, G2_2, G1_0, G1_1, G1_2 (width 6) or G2_0, G1_0 (width 2) at ``u``
    (any shape): shape (width,) + u.shape."""
    tab, step = _limb_table()[width]
    umax = float(u.max())
    x = (u - _TAB_U0) * (1.0 / _TAB_DU)
    if umax > _TAB_UM - 1.0:  # the coarse nodes (x > _TAB_NM only beyond u = 40)
        hi = x > _TAB_NM
        if hi.any():
            x = np.where(hi, _TAB_NM + (u - _TAB_UM) * (1.0 / _TAB_DU2), x)
    np.clip(x, 0.0, tab.shape[1] - 2.0, out=x)
    i = x.astype(np.intp)
    x -= i
    out = tab.take(i, axis=1)  # (much faster than fancy indexing)
    out += x * step.take(i, axis=1)
    lim = _TAB_U1 - 2.0 * _TAB_DU2
    if umax > lim:
        far = np.moveaxis(_limb_asymptotic(np.maximum(u, lim)), -1, 0)
        out = np.where(u > lim, far if width == 6 else far[[0, 3]], out)
    return out


def _harmonics(theta: np.ndarray, order: int) -> np.ndarray:
    cols = [np.ones_like(theta)]
    for k in range(1, order + 1):
        cols += [np.cos(k * theta), np.sin(k * theta)]
    return np.stack(cols)


def _conic(cx, cy, a, b, ang) -> np.ndarray:
    """Ellipse as q = (cx, cy, m11, m12, m22): the points p with (p - c)^T M (p - c) = 1."""
    c, s = math.cos(ang), math.sin(ang)
    ia, ib = 1.0 / (a * a), 1.0 / (b * b)
    return np.array([cx, cy, c * c * ia + s * s * ib, c * s * (ia - ib), s * s * ia + c * c * ib])


def _conic_axes(q) -> tuple[float, float, float]:
    """(major, minor, angle) of the conic q; angle in (-pi/2, pi/2]."""
    m11, m12, m22 = q[2], q[3], q[4]
    tr = m11 + m22
    disc = math.sqrt(max(0.0, 0.25 * (m11 - m22) ** 2 + m12 * m12))
    lo, hi = 0.5 * tr - disc, 0.5 * tr + disc
    ang = 0.5 * math.atan2(-2.0 * m12, m22 - m11)  # the small eigenvalue's direction: the major axis
    if ang <= -math.pi / 2:
        ang += math.pi
    return 1.0 / math.sqrt(max(lo, 1e-300)), 1.0 / math.sqrt(max(hi, 1e-300)), ang


def _conic_area(q) -> float:
    return math.pi / math.sqrt(max(q[2] * q[4] - q[3] * q[3], 1e-300))


def _conic_dist(X, Y, q, jac: bool = False):
    """Inside-positive distance to the ellipse q, to first order (exact for a circle),
    and with ``jac`` its derivatives with respect to q, shape (5, N)."""
    q0, q1, q2, q3, q4 = (float(v) for v in q)  # Python floats: cheaper scalars, the same arithmetic
    x = X - q0
    y = Y - q1
    gx = q2 * x + q3 * y
    gy = q3 * x + q4 * y
    rho = x * gx
    rho += y * gy
    np.maximum(rho, 1e-12, out=rho)
    np.sqrt(rho, out=rho)
    gn = gx * gx
    gn += gy * gy
    np.sqrt(gn, out=gn)
    gn += 1e-12
    d = 1.0 - rho
    d *= rho
    d /= gn
    if not jac:
        return d
    # from d rho^2 / dq and d |g|^2 / dq (written in place: the same operations, in the same order,
    # as f1 = (1 - 2 rho) / (2 rho |g|), f2 = d / |g|^2, dd[0] = -2 f1 gx + f2 (gx q2 + gy q3), ...)
    r2 = 2.0 * rho
    f1 = 1.0 - r2
    r2 *= gn
    f1 /= r2
    gn *= gn
    f2 = d / gn
    a2 = 2.0 * f1
    dd = np.empty((5, x.size))
    for k, (g, c0, c1) in enumerate(((gx, q2, q3), (gy, q3, q4))):  # f2 (gx c0 + gy c1) - 2 f1 g
        o = dd[k]
        np.multiply(gx, c0, out=o)
        o += gy * c1
        o *= f2
        o -= a2 * g
    for k, (v, g) in ((2, (x, gx)), (4, (y, gy))):  # v (f1 v - f2 g)
        o = dd[k]
        np.multiply(f1, v, out=o)
        o -= f2 * g
        o *= v
    o = dd[3]  # 2 f1 x y - f2 (gx y + gy x)
    np.multiply(gx, y, out=o)
    o += gy * x
    o *= f2
    np.subtract((a2 * x) * y, o, out=o)
    return d, dd


def _ray_edges(dw, cx, cy, a, b, ang, sigma0, noise):
    """Outermost strong maximum of -dI/dr on M radial rays from (cx, cy).

    ``a, b, ang``: an ellipse that predicts the edge radius roughly (within -40 %
    / +35 %).  The background-subtracted window is sampled bilinearly every
    0.25 px, smoothed by 0.5 px along the ray and differentiated; on each ray the
    outermost local maximum of -dI/dr above 0.3 of the ray's largest (and above
    4 times the derivative's noise) is the edge, refined by a parabola.  Returns (theta, r, ok, sigma,
    s2): the ray angles, edge radii, usable rays, the PSF sigma from the median
    width of the gradient peaks, and that median squared width (px^2).
    """
    step = 0.25
    rm = math.sqrt(a * b)
    m = int(min(180, max(64, round(2.0 * math.pi * rm))))
    th = (np.arange(m) + 0.5) * (2.0 * math.pi / m)
    ct, st = np.cos(th), np.sin(th)
    rexp = 1.0 / np.sqrt((np.cos(th - ang) / a) ** 2 + (np.sin(th - ang) / b) ** 2)
    rlo = np.maximum(0.5, 0.6 * rexp - 1.0)
    ns = int(math.ceil(float((1.35 * rexp + 3.0 * sigma0 + 3.0 - rlo).max()) / step)) + 1
    r = rlo[:, None] + step * np.arange(ns, dtype=np.float64)[None, :]
    mx = (cx + r * ct[:, None]).astype(np.float32)
    my = (cy + r * st[:, None]).astype(np.float32)
    p = cv2.remap(dw, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    p = cv2.GaussianBlur(p, (9, 1), 2.0, borderType=cv2.BORDER_REPLICATE)  # 0.5 px along the ray
    gr = np.zeros_like(p)
    gr[:, 1:-1] = (p[:, :-2] - p[:, 2:]) * (0.5 / step)
    # the derivative's noise, from the samples well outside the expected edge and
    # inside the window (beyond it the border is replicated)
    hh, ww = dw.shape
    out = ((r > (1.15 * rexp + 3.0 * sigma0 + 1.5)[:, None]) & (mx >= 1) & (mx <= ww - 2)
           & (my >= 1) & (my <= hh - 2))
    out[:, [0, -1]] = False
    tail = gr[out]
    if tail.size >= 50:
        gnoise = _MAD_TO_SIGMA * float(np.median(np.abs(tail - np.median(tail))))
    else:
        gnoise = noise
    thr = np.maximum(0.3 * gr.max(axis=1), 4.0 * max(gnoise, 0.1 * noise))
    mid = gr[:, 1:-1]
    pk = (mid >= gr[:, :-2]) & (mid > gr[:, 2:]) & (mid >= thr[:, None])
    has = pk.any(axis=1)
    k = np.clip(ns - 2 - np.argmax(pk[:, ::-1], axis=1), 1, ns - 2)
    rows = np.arange(m)
    gm, g0, gp = gr[rows, k - 1], gr[rows, k], gr[rows, k + 1]
    den = gm - 2.0 * g0 + gp
    neg = den < 0
    off = np.where(neg, 0.5 * (gm - gp) / np.where(neg, den, -1.0), 0.0)
    re = r[rows, k] + step * np.clip(off, -1.0, 1.0)
    ok = has & neg
    # width of the gradient peak (a Gaussian's g / g'' = -s^2): PSF, pixel (1/12),
    # bilinear interpolation (1/6 on average) and the 0.5 px smoothing
    s2 = np.where(neg, -g0 / np.where(neg, den, -1.0), np.nan) * (step * step)
    s2m = float(np.median(s2[ok])) if ok.any() else sigma0**2 + _VAR_PIX + _VAR_BILINEAR + 0.25
    sig = math.sqrt(max(0.0, s2m - 0.25 - _VAR_BILINEAR - _VAR_PIX))
    # drop rays that disagree with their neighbours
    if ok.sum() >= 8:
        rr = np.where(ok, re, np.median(re[ok]))
        idx = (np.arange(m)[:, None] + np.arange(-3, 4)[None, :]) % m
        dev = np.abs(rr - np.median(rr[idx], axis=1))
        ok &= dev <= max(0.5, 4.0 * _MAD_TO_SIGMA * float(np.median(dev[ok])))
    return th, re, ok, sig, s2m


class _LimbData:
    """The pixels a limb fit uses, and what does not change during the fit."""

    def __init__(self, X, Y, z, q0):
        self.X, self.Y, self.z = X, Y, z
        th = np.arctan2(Y - q0[1], X - q0[0])
        self.H = _harmonics(th, _MAX_ORDER)
        # a pixel's box seen along the (radial) normal: box(w) * box(n), w, n = |cos|, |sin|,
        # a trapezoid (n kept at 0.15 px or more, so that its second difference below stays
        # well conditioned; the variance is kept)
        ac, as_ = np.abs(np.cos(th)), np.abs(np.sin(th))
        n = np.maximum(np.minimum(ac, as_), 0.15)
        w = np.sqrt(1.0 - n * n)
        self.e = np.stack([0.5 * (w + n), 0.5 * (w - n), -0.5 * (w - n), -0.5 * (w + n)])  # (4, N)
        self.inv_area = 1.0 / (w * n)
        self._rows: dict = {}

    def rows(self, terms):
        """For a limb model: its rows' basis indices (L,) and their harmonics (L, N)
        (the background's three rows excluded), built once a model."""
        r = self._rows.get(terms)
        if r is None:
            jrow = np.array([j for j, order in terms for _ in range(2 * order + 1)], dtype=np.intp)
            hrow = np.array([k for _, order in terms for k in range(2 * order + 1)], dtype=np.intp)
            r = self._rows[terms] = (jrow, self.H[hrow])
        return r


class _LimbGeometry:
    """What a limb model needs at (q, sigma) whatever its terms: the edge distances and
    their derivatives with respect to q, the pixels' trapezoid sums of the tabulated
    bases, and the mean radius (one per fit step, shared by nested models). ``base``: a
    geometry at the same (q, sigma) for fewer bases, whose distances are taken over."""

    __slots__ = ("q", "sig", "d", "dd", "rm", "u", "S", "SU", "nb")

    def __init__(self, data: _LimbData, q, sig, nb, base: "_LimbGeometry | None" = None):
        self.q, self.sig, self.nb = q, sig, nb
        if base is not None:
            d, dd, rm, u = base.d, base.dd, base.rm, base.u
        else:
            d, dd = _conic_dist(data.X, data.Y, q, jac=True)
            rm = (q[2] * q[4] - q[3] * q[3]) ** -0.25
            dp = d - (sig * sig + _VAR_PIX) / (2.0 * rm)  # the 2-D blur of a curved edge moves it inwards
            u = (dp[None, :] + data.e) * (1.0 / sig)  # (4, N)
        self.u = u
        t = _limb_lookup(u, 6 if nb > 1 else 2)  # (6 or 2, 4, N)
        g1 = t.shape[0] // 2  # where the G1 rows start
        # the pixel's trapezoid (corner signs + - - +): second differences of G2 (the
        # value) and G1 (its u-derivative)
        self.S = t[:, 0] - t[:, 1] - t[:, 2] + t[:, 3]  # (2 g1, N)
        su = t[g1:] * u
        self.SU = su[:, 0] - su[:, 1] - su[:, 2] + su[:, 3]  # (g1, N)
        self.d, self.dd, self.rm = d, dd, rm


def _limb_eval(data: _LimbData, q, sig, terms, geo: _LimbGeometry | None = None):
    """The limb model at (q, sigma): basis rows Bt (L, N), their derivatives with respect
    to the edge distance (Dd) and to sigma (Ds), the distance's derivatives with respect
    to q (5, N), the mean radius, and the geometry (``geo``: one already computed at
    (q, sigma), reused, or widened to more bases)."""
    nb = 1 + max(j for j, _ in terms)  # bases used: their columns of the tables
    if geo is None or geo.nb < nb:
        geo = _LimbGeometry(data, q, sig, nb, base=geo)
    d, rm, S, SU = geo.d, geo.rm, geo.S, geo.SU
    g1 = SU.shape[0]
    # every basis at once: c_j = sigma^(p_j + 1) / pixel area, value, d/d distance, d/d sigma
    C = np.array([sig ** (_P_EXP[j] + 1.0) for j in range(nb)])[:, None] * data.inv_area
    V = (C * sig) * S[:nb]
    VD = C * S[g1 : g1 + nb]
    VS = C * (_P_EXP_ARR[:nb, None] * S[:nb] - SU[:nb])
    if nb > 1:  # sqrt(d) (1 - d / 2R)^(1/2): exactly a sphere's cos(theta) near and away from the rim
        fac = np.sqrt(np.clip(1.0 - np.maximum(d, 0.0) / (2.0 * rm), 1e-6, 1.0))
        VD[1] = VD[1] * fac - np.where(d > 0, 0.25 / (rm * fac), 0.0) * V[1]
        V[1] *= fac
        VS[1] *= fac
    jrow, hr = data.rows(terms)
    nt = jrow.size
    Bt = np.empty((nt + 3, d.size))
    Dd = np.zeros((nt + 3, d.size))
    Ds = np.zeros((nt + 3, d.size))
    np.multiply(hr, V[jrow], out=Bt[:nt])
    np.multiply(hr, VD[jrow], out=Dd[:nt])
    np.multiply(hr, VS[jrow], out=Ds[:nt])
    Bt[nt:] = data.H[:3]  # the background: a constant and a gradient
    return Bt, Dd, Ds, geo.dd, rm, geo


def _solve_spd(A, b):
    try:
        return np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=None)[0]


_FIT_INDEX: dict = {}


def _fit_index(npar: int) -> tuple[np.ndarray, np.ndarray]:
    """The parameters other than sigma (held on its bound), and the diagonal's indices, of a fit of
    ``npar`` parameters (built once a size)."""
    r = _FIT_INDEX.get(npar)
    if r is None:
        r = _FIT_INDEX[npar] = (np.r_[0:5, 6:npar], np.arange(npar))
    return r


def _limb_fit(data: _LimbData, q0, sig0, terms, n_iter=15, geo: _LimbGeometry | None = None) -> dict:
    """Levenberg-Marquardt fit of the limb model: the conic q, the PSF sigma (as its
    variance, nearly linear in the model, so that a sharp edge reaches the bound at
    once) and the linear shading and background coefficients (solved at every step).

    ``geo``: the geometry at (q0, sig0) where already computed (a nested fit's start).

    Returns a dict: q, sigma, cost (sum of squared residuals), dof, var_area (formal
    variance of the ellipse's area), coef, geo (the geometry at the result).
    """
    z = data.z
    q = np.asarray(q0, dtype=np.float64).copy()
    sig = max(_SIG_MIN, float(sig0))
    if geo is not None and not (geo.sig == sig and np.array_equal(geo.q, q)):
        geo = None
    Bt, Dd, Ds, dd, rm, geo = _limb_eval(data, q, sig, terms, geo)
    coef = _solve_spd(Bt @ Bt.T, Bt @ z)
    res = z - coef @ Bt
    cost = float(res @ res)
    lam = 1e-3
    Jt = None
    npar = 6 + Bt.shape[0]
    keep, diag = _fit_index(npar)
    for _ in range(n_iter):
        dm = coef @ Dd  # d model / d distance
        Jt = np.empty((npar, z.size))
        np.multiply(dd, dm, out=Jt[:5])
        Jt[5] = (coef @ Ds - dm * (sig / rm)) * (0.5 / sig)
        Jt[6:] = Bt
        A = Jt @ Jt.T
        gvec = Jt @ res
        dg = A.diagonal() + 1e-12 * (A.trace() + 1.0)
        moved = None
        for _try in range(6):
            Al = A.copy()
            Al[diag, diag] += lam * dg
            stp = _solve_spd(Al, gvec)
            v = sig * sig
            if v + stp[5] < _SIG_MIN**2:  # on the bound: a step with sigma held there
                stp = np.zeros_like(stp)
                stp[keep] = _solve_spd(Al[np.ix_(keep, keep)], gvec[keep])
                stp[5] = _SIG_MIN**2 - v
            qn = q + stp[:5]
            sn = math.sqrt(min(36.0, max(_SIG_MIN**2, v + float(stp[5]))))
            if not (qn[2] > 0 and qn[4] > 0 and qn[2] * qn[4] > qn[3] ** 2):
                lam *= 10.0
                continue
            Btn, Ddn, Dsn, ddn, rmn, geon = _limb_eval(data, qn, sn, terms)
            cn = _solve_spd(Btn @ Btn.T, Btn @ z)
            rn = z - cn @ Btn
            costn = float(rn @ rn)
            if costn <= cost:
                # the largest move of the edge (px): of the centre, or of a radius
                moved = max(abs(stp[0]), abs(stp[1]), 0.5 * max(abs(stp[2]), abs(stp[3]), abs(stp[4])) * rm**3)
                q, sig, coef, cost, res = qn, sn, cn, costn, rn
                Bt, Dd, Ds, dd, rm, geo = Btn, Ddn, Dsn, ddn, rmn, geon
                lam = max(lam * 0.1, 1e-7)
                break
            lam *= 10.0
        if moved is None or moved < 5e-4:
            break
    dof = max(1, z.size - (Jt.shape[0] if Jt is not None else 6))
    var_area = math.inf
    if Jt is not None:
        try:
            cov = np.linalg.inv(Jt @ Jt.T) * (cost / dof)
            area = _conic_area(q)
            det = q[2] * q[4] - q[3] ** 2
            gq = -0.5 * area / det * np.array([q[4], -2.0 * q[3], q[2]])
            var_area = float(gq @ cov[2:5, 2:5] @ gq)
        except np.linalg.LinAlgError:
            pass
    return {"q": q, "sigma": sig, "cost": cost, "dof": dof, "var_area": var_area, "coef": coef, "geo": geo}


def _ramp(x: float, lohi: tuple[float, float]) -> float:
    return min(1.0, max(0.0, (x - lohi[0]) / (lohi[1] - lohi[0])))


def _fstat(fa: dict, fb: dict) -> float:
    """F statistic of the terms fit b adds to the nested fit a."""
    dp = max(1, fa["dof"] - fb["dof"])
    return ((fa["cost"] - fb["cost"]) / dp) / max(fb["cost"] / fb["dof"], 1e-300)


def _conic_along_rays(q, cx, cy, th) -> np.ndarray:
    """Distance from (cx, cy), inside the conic q, to it along the directions th."""
    xr, yr = np.cos(th), np.sin(th)
    ox, oy = cx - q[0], cy - q[1]
    aa = q[2] * xr * xr + 2.0 * q[3] * xr * yr + q[4] * yr * yr
    bb = 2.0 * (q[2] * ox * xr + q[3] * (ox * yr + oy * xr) + q[4] * oy * yr)
    cc = q[2] * ox * ox + 2.0 * q[3] * ox * oy + q[4] * oy * oy - 1.0
    return (-bb + np.sqrt(np.maximum(bb * bb - 4.0 * aa * cc, 0.0))) / (2.0 * aa)


def _edge_silhouette(dw, valid, cx, cy, major, minor, ang, sigma0, noise, method, shaded=True):
    """The true silhouette from its edge (see the module notes).

    ``dw``: the background-subtracted window; ``valid``: its pixels the fit may use;
    ``(cx, cy), major, minor, ang``: a first ellipse (coverage moments); ``sigma0``: a
    first edge blur, px; ``noise``: the local noise; ``method``: 'edge' (the limb fit)
    or 'gradient' (the rays alone); ``shaded``: whether the shaded limb models are
    tried (False: the flat model alone, for a printed target).

    Returns None when the edge cannot be measured, else a dict: area (px^2), centre
    (window coordinates), axes (major, minor, angle), sigma (PSF, px), shading (the
    weight of the shaded-limb model, 0..1), method, and for 'edge' the three fits.
    """
    if not (major > 1.0 and minor > 0.5):
        return None
    th, re, ok, sig_r, s2m = _ray_edges(dw, cx, cy, major, minor, ang, sigma0, noise)
    n_ok = int(ok.sum())
    if n_ok < max(12, th.size // 2):
        return None
    px = cx + re[ok] * np.cos(th[ok])
    py = cy + re[ok] * np.sin(th[ok])
    try:
        (ecx, ecy), (ew, eh), angd = cv2.fitEllipseDirect(np.column_stack([px, py]).astype(np.float32))
    except cv2.error:
        return None
    ea, eb = 0.5 * ew, 0.5 * eh
    if not (np.isfinite([ecx, ecy, ea, eb]).all() and ea > 1.0 and eb > 1.0):
        return None
    rm0 = math.sqrt(major * minor)
    if math.hypot(ecx - cx, ecy - cy) > 0.5 * rm0 or not 0.5 < math.sqrt(ea * eb) / rm0 < 2.0:
        return None
    q_init = _conic(ecx, ecy, ea, eb, math.radians(angd))

    if method == "gradient":
        # the curve's area, 1/2 sum r^2 dtheta (rays without an edge: from the ellipse), plus the
        # pi s^2 by which a blurred curved edge's gradient maximum lies inside (s^2: the blur
        # variance across the edge, PSF, pixel and interpolation)
        rr = np.where(ok, re, _conic_along_rays(q_init, cx, cy, th))
        dth = 2.0 * math.pi / th.size
        a_c = 0.5 * float((rr * rr).sum()) * dth
        area = a_c + math.pi * max(0.0, s2m - 0.25)
        # the curve's centroid: (1/3) int r^3 (cos, sin) dtheta / A
        gx = cx + float((rr**3 * np.cos(th)).sum()) * dth / (3.0 * a_c)
        gy = cy + float((rr**3 * np.sin(th)).sum()) * dth / (3.0 * a_c)
        aj, an, angr = _conic_axes(q_init)
        s = math.sqrt(area / (math.pi * aj * an))
        return {"area": area, "centre": (gx, gy), "axes": (aj * s, an * s, angr), "sigma": sig_r,
                "shading": math.nan, "area_std": math.nan, "method": "gradient"}

    # ---- the limb fit, on the pixels from d_out outside to d_in inside the ellipse
    h, w = dw.shape

    def limb_pixels(q, sig):
        a, b, _ = _conic_axes(q)
        sig_tot = math.sqrt(sig * sig + _VAR_PIX)
        d_out = 3.0 * sig_tot + 1.5
        d_in = min(max(_D_IN[0] * sig_tot + _D_IN[1], _D_IN[2]), _D_IN[3] * math.sqrt(a * b))
        ext = a + d_out + 1.0
        bx0, by0 = max(0, int(q[0] - ext)), max(0, int(q[1] - ext))
        bx1, by1 = min(w, int(q[0] + ext) + 2), min(h, int(q[1] + ext) + 2)
        Yg, Xg = np.mgrid[by0:by1, bx0:bx1].astype(np.float64)
        d0 = _conic_dist(Xg, Yg, q)
        sel = (d0 >= -d_out) & (d0 <= d_in) & valid[by0:by1, bx0:bx1]
        if int(sel.sum()) < _MIN_LIMB_PX:
            return None
        return _LimbData(Xg[sel], Yg[sel], dw[by0:by1, bx0:bx1][sel].astype(np.float64), q)

    rme = math.sqrt(ea * eb)
    data = limb_pixels(q_init, sig_r)
    if data is None:
        return None
    try:
        f0 = _limb_fit(data, q_init, min(4.0, sig_r), _TERMS_FLAT)
        if f0["sigma"] > 1.25 * sig_r + 0.15:
            # a wider edge than the rays saw (blur at low contrast, or a shaded rim, which
            # the flat model takes for blur): the band again, for it
            data = limb_pixels(f0["q"], f0["sigma"])
            if data is None:
                return None
            f0 = _limb_fit(data, f0["q"], f0["sigma"], _TERMS_FLAT)
        if not shaded:
            return _flat_result(f0, ecx, ecy, ea, eb, rme)
        f1 = _limb_fit(data, f0["q"], f0["sigma"], _TERMS_SHADED, geo=f0["geo"])
        f01 = _fstat(f0, f1)
        # the asymmetric terms (where the shading matters at all): one Levenberg-Marquardt
        # step from the symmetric fit
        f2 = (_limb_fit(data, f1["q"], f1["sigma"], _TERMS_ASYM, n_iter=1, geo=f1["geo"])
              if f01 > _SHADING_F[0] else None)
    except (np.linalg.LinAlgError, FloatingPointError, ValueError):
        return None
    # the asymmetric shading in proportion to its significance (F test)
    q1, s1, v1, w2 = f1["q"], f1["sigma"], f1["var_area"], 0.0
    if f2 is not None:
        w2 = _ramp(_fstat(f1, f2), _SHADING_F_ASYM)
        q1 = q1 + w2 * (f2["q"] - q1)
        s1 = s1 + w2 * (f2["sigma"] - s1)
        v1 = v1 + w2 * (f2["var_area"] - v1)
    # the shaded limb where its terms are significant (F) and change the area
    # significantly (t), or where the flat limb is plainly wrong (F very large)
    q0 = f0["q"]
    t = abs(_conic_area(q1) - _conic_area(q0)) / math.sqrt(max(v1 - f0["var_area"], 0.05 * v1, 1e-12))
    wgt = _ramp(f01, _SHADING_F) * max(_ramp(t, _SHADING_T), _ramp(f01, _SHADING_F_SURE))
    q = q0 + wgt * (q1 - q0)
    sig = f0["sigma"] + wgt * (s1 - f0["sigma"])
    var = f0["var_area"] + wgt * (v1 - f0["var_area"])
    if not (np.isfinite(q).all() and q[2] * q[4] - q[3] ** 2 > 0):
        return None
    area = _conic_area(q)
    if math.hypot(q[0] - ecx, q[1] - ecy) > 0.25 * rme + 1.0 or not 0.7 < area / (math.pi * ea * eb) < 1.4:
        return None
    return {"area": area, "centre": (float(q[0]), float(q[1])), "axes": _conic_axes(q), "sigma": sig,
            "shading": wgt, "area_std": math.sqrt(var) if var >= 0 else math.nan, "method": "edge",
            "t": t, "w2": w2, "fits": (f0, f1, f2)}


def _flat_result(f0, ecx, ecy, ea, eb, rme):
    """The flat limb fit as the silhouette (``limb_model='flat'``), with the same checks."""
    q = f0["q"]
    if not (np.isfinite(q).all() and q[2] * q[4] - q[3] ** 2 > 0):
        return None
    area = _conic_area(q)
    if math.hypot(q[0] - ecx, q[1] - ecy) > 0.25 * rme + 1.0 or not 0.7 < area / (math.pi * ea * eb) < 1.4:
        return None
    var = f0["var_area"]
    return {"area": area, "centre": (float(q[0]), float(q[1])), "axes": _conic_axes(q), "sigma": f0["sigma"],
            "shading": 0.0, "area_std": math.sqrt(var) if var >= 0 else math.nan, "method": "edge",
            "t": math.nan, "w2": 0.0, "fits": (f0, None, None)}
