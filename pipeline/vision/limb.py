"""The edge-based silhouette of a target: radial max-gradient rays and the limb-model fit.

What :func:`pipeline.vision.blobs.extract_blob` measures a target's area and
centre with (its module notes give the method and why): rays from the first
ellipse find the edge (:func:`_ray_edges`), an ellipse through those edge
points starts a Levenberg-Marquardt fit of the blurred, pixel-averaged limb
model to the pixels near the edge (:func:`_limb_fit`; its loop compiled, in
:mod:`pipeline.vision.limb_kernel`), nested models (flat,
shaded, asymmetric shading) chosen by F and t tests (:func:`_edge_silhouette`).
The model's unit-blurred bases are tabulated once (:func:`build_tables`, before
a pool of workers forks, so that they share them).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from pipeline.vision.limb_basis import (  # noqa: F401  (build_tables, _limb_table: this module's API too)
    _SIG_MIN,
    _VAR_PIX,
    _limb_table,
    build_tables,
    kernel_source_id,
)

_MAD_TO_SIGMA = 1.4826


def _median(x: np.ndarray):
    """``np.median(x)`` of a 1-D float array, to the bit, by one partition.

    numpy partitions at three places (the two middle ones and the last, for its NaN check), which
    on the 10^4 values of the detection's noise estimate takes ~5x one partition's time; here the
    upper middle is the partition's, the lower middle the largest value below it, and NaN is found
    by the maximum above it (a NaN sorts last, and a maximum propagates it). The mean of the two
    middle values is numpy's (their sum, halved, in ``x``'s dtype). Other arrays go to np.median.

    Parameters
    ----------
    x : (N,) float array

    Returns
    -------
    numpy floating scalar of ``x``'s dtype (NaN where ``x`` holds one, or is empty, with numpy's warning)
    """
    x = np.asarray(x)
    n = x.size
    if x.ndim != 1 or n < 2 or x.dtype.kind != "f":
        return np.median(x)
    k = n // 2
    p = np.partition(x, k)
    hi = p[k]
    if np.isnan(p[k:].max()):
        return x.dtype.type(np.nan)
    if n % 2:
        return hi
    return (p[:k].max() + hi) / x.dtype.type(2)
# the limb model's unit-blurred bases, their constants and table: pipeline.vision.limb_basis
_VAR_BILINEAR = 1.0 / 6.0  # mean variance bilinear interpolation adds (the 'gradient' rays)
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


def _conic_dist(X, Y, q):
    """Inside-positive distance to the ellipse q, to first order (exact for a circle): the
    pixels a limb fit takes (the kernel computes it, and its derivatives, at every step)."""
    q0, q1, q2, q3, q4 = (float(v) for v in q)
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
    return d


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
        gnoise = _MAD_TO_SIGMA * float(_median(np.abs(tail - _median(tail))))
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
    s2m = float(_median(s2[ok])) if ok.any() else sigma0**2 + _VAR_PIX + _VAR_BILINEAR + 0.25
    sig = math.sqrt(max(0.0, s2m - 0.25 - _VAR_BILINEAR - _VAR_PIX))
    # drop rays that disagree with their neighbours
    if ok.sum() >= 8:
        rr = np.where(ok, re, _median(re[ok]))
        idx = (np.arange(m)[:, None] + np.arange(-3, 4)[None, :]) % m
        win = rr[idx]
        # each ray's 7 neighbours' median: their 4th smallest (np.median's, one partition; NaN: numpy's)
        local = np.partition(win, 3, axis=1)[:, 3] if np.isfinite(rr).all() else np.median(win, axis=1)
        dev = np.abs(rr - local)
        ok &= dev <= max(0.5, 4.0 * _MAD_TO_SIGMA * float(_median(dev[ok])))
    return th, re, ok, sig, s2m


class _LimbData:
    """The pixels a limb fit uses, and what does not change during the fit (as the kernel takes them:
    C-ordered float64)."""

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


def _term_rows(terms) -> tuple[int, np.ndarray, np.ndarray]:
    """A limb model's bases used, and its shading rows' basis and harmonic indices (L,) (the
    background's three rows excluded)."""
    r = _TERM_ROWS.get(terms)
    if r is None:
        jrow = np.array([j for j, order in terms for _ in range(2 * order + 1)], dtype=np.int64)
        hrow = np.array([k for _, order in terms for k in range(2 * order + 1)], dtype=np.int64)
        r = _TERM_ROWS[terms] = (1 + max(j for j, _ in terms), jrow, hrow)
    return r


_TERM_ROWS: dict = {}
_KERNEL = None
def _kernel():
    """The compiled limb fit: the ahead-of-time module ``_limb_aot`` where it was built from this
    source (``make install``), else numba's JIT of the same source (compiled once, cached)."""
    global _KERNEL
    if _KERNEL is None:
        from pipeline.aot import load

        mod = load("pipeline.vision._limb_aot", kernel_source_id())
        fit = None if mod is None else mod.limb_fit
        if fit is None:
            from pipeline.vision.limb_kernel import jit_limb_fit

            fit = jit_limb_fit()
        _KERNEL = fit
    return _KERNEL


def kernel_kind() -> str:
    """'ahead-of-time' or 'jit': how this process's limb fit is compiled."""
    return "jit" if getattr(_kernel(), "__module__", "") == "pipeline.vision.limb_kernel" else "ahead-of-time"


def _limb_fit(data: _LimbData, q0, sig0, terms, n_iter=15) -> dict:
    """Levenberg-Marquardt fit of the limb model: the conic q, the PSF sigma (as its
    variance, nearly linear in the model, so that a sharp edge reaches the bound at
    once) and the linear shading and background coefficients (solved at every step);
    compiled (:mod:`pipeline.vision.limb_kernel`).

    Returns a dict: q, sigma, cost (sum of squared residuals), dof, var_area (formal
    variance of the ellipse's area), coef, steps; raises FloatingPointError where the
    fit is not finite.
    """
    nb, jrow, hrow = _term_rows(terms)
    out = _kernel()(data.X, data.Y, data.z, data.H, data.e, data.inv_area, _limb_table(),
                    np.array(q0, dtype=np.float64), float(sig0), nb, jrow, hrow, int(n_iter))
    if not np.isfinite(out[:8]).all():
        raise FloatingPointError("the limb fit is not finite")
    return {"q": out[:5].copy(), "sigma": float(out[5]), "cost": float(out[6]), "dof": int(out[7]),
            "var_area": float(out[8]), "steps": int(out[10]), "coef": out[11:].copy()}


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
        f1 = _limb_fit(data, f0["q"], f0["sigma"], _TERMS_SHADED)
        f01 = _fstat(f0, f1)
        # the asymmetric terms (where the shading matters at all): one Levenberg-Marquardt
        # step from the symmetric fit
        f2 = (_limb_fit(data, f1["q"], f1["sigma"], _TERMS_ASYM, n_iter=1)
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
