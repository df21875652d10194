"""The chi-square distribution's tail and quantile.

``scipy.stats`` costs 0.3 s to import and ``scipy.special`` 0.2-0.25 s, more
than the rest of ``basecal run``'s start-up; ``basecal run`` asks for a
handful of values at small integer degrees of freedom (its consistency
checks: 3 and 6; the collinearity screen: 2 N - 2 and so on). Those take
the closed forms in Python floats (exact series, no import): for an integer
``k`` the tail of chi-square(k) at ``x`` is, with ``h = x / 2``,

* ``k`` even: ``exp(-h) sum_{i < k/2} h^i / i!``;
* ``k`` odd: ``erfc(sqrt(h)) + exp(-h) sum_{i < (k-1)/2} h^(i+1/2) / Gamma(i + 3/2)``,

every term positive (no cancellation). The largest term is computed in
Loader's saddle-point form (R's ``dpois_raw``: ``stirlerr`` and ``bd0``,
accurate to a few ulps absolute in log, where the direct
``-h + i log h - log i!`` loses ~1e-16 (h + i log h) to cancellation), the
others by their ratio away from it until negligible: ~1e-13 relative at any
k up to :data:`FAST_MAX_DOF` (checked against mpmath: scipy's ``chdtrc`` is
itself ~2e-12 off at a few thousand dof), ~0.1-2 ms a value. The quantile is
the root of the log tail, by Newton's steps kept in a bracket. Up to 100,000
dof: a 10,000-frame run's residual test (3 N - 6 dof) needs no scipy.
Anything else (many values, other degrees of freedom) is scipy's
``chdtrc`` and ``gammaincinv``; both agree to 1e-11 relative (tested).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["chi2_sf", "chi2_ppf"]

#: At most this many values, at integer degrees of freedom up to FAST_MAX_DOF: the closed forms.
FAST_MAX_VALUES = 64
FAST_MAX_DOF = 100_000


def _fast(dof: np.ndarray, size: int) -> bool:
    if size > FAST_MAX_VALUES:
        return False
    k = dof.ravel()
    return bool(np.all((k >= 1) & (k <= FAST_MAX_DOF) & (k == np.round(k))))


#: The quantile's Newton steps stop below this relative step (the log tail's own rounding, ~1e-13
#: absolute, moves the root by about as much at large k: a smaller tolerance only bisects the noise).
PPF_XTOL = 1e-14
#: Stirling's series of ``log Gamma(n + 1) - (n + 1/2) log n + n - log sqrt(2 pi)`` beyond :data:`_STIRLING_MIN`.
_STIRLING = (1.0 / 12, 1.0 / 360, 1.0 / 1260, 1.0 / 1680, 1.0 / 1188)
_STIRLING_MIN = 15.0
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
#: Terms this far (in log) below the largest are left out of the sum (below the smallest double, relatively).
_LOG_NEGLIGIBLE = 750.0


def _stirlerr(n: float) -> float:
    """``log Gamma(n + 1) - (n + 1/2) log n + n - log sqrt(2 pi)``, n > 0 (Loader's ``stirlerr``)."""
    if n > _STIRLING_MIN:
        nn = n * n
        s0, s1, s2, s3, s4 = _STIRLING
        return (s0 - (s1 - (s2 - (s3 - s4 / nn) / nn) / nn) / nn) / n
    return math.lgamma(n + 1.0) - (n + 0.5) * math.log(n) + n - _LOG_SQRT_2PI


def _bd0(x: float, m: float) -> float:
    """``x log(x / m) + m - x`` without its cancellation near ``x = m`` (Loader's ``bd0``), x, m > 0."""
    if abs(x - m) < 0.1 * (x + m):
        v = (x - m) / (x + m)
        s = (x - m) * v
        ej = 2.0 * x * v
        v2 = v * v
        j = 1
        while True:
            ej *= v2
            s1 = s + ej / (2 * j + 1)
            if s1 == s:
                return s1
            s = s1
            j += 1
    return x * math.log(x / m) + m - x


def _log_term(nu: float, h: float) -> float:
    """``log(h^nu exp(-h) / Gamma(nu + 1))``, nu >= 0, h > 0, to a few ulps *absolute* (the saddle-point
    form of Loader, as R's ``dpois_raw``: the direct form loses ~1e-16 (h + nu log h) to cancellation)."""
    if nu == 0.0:
        return -h
    return -_stirlerr(nu) - _bd0(nu, h) - _LOG_SQRT_2PI - 0.5 * math.log(nu)


def _log_sf_int(x: float, k: int) -> float:
    """log P(X >= x), X ~ chi-square(k), k a positive integer (x > 0, finite).

    The tail is ``sum_{i < n} t_i`` (plus ``erfc(sqrt(h))`` for odd k), ``t_i = h^nu exp(-h) / Gamma(nu + 1)``
    with ``nu = i`` (k even) or ``i + 1/2`` (odd). The largest term is computed directly
    (:func:`_log_term`), the others by the ratio ``t_(i+1) / t_i = h / (nu + 1)`` away from it, until they
    are negligible: the terms that matter are a few steps from the largest, so the rounding of the
    recurrence does not grow with k."""
    h = 0.5 * x
    lh = math.log(h)
    n, off = (k // 2, 0.0) if k % 2 == 0 else ((k - 1) // 2, 0.5)
    start = 0.0 if k % 2 == 0 else math.erfc(math.sqrt(h))
    ls = math.log(start) if start > 0.0 else -math.inf
    if n == 0:
        return ls
    j = min(n - 1, max(0, int(h - off)))  # the largest term (the ratio h / (nu + 1) falls through 1 there)
    top = _log_term(j + off, h)
    floor = top - _LOG_NEGLIGIBLE
    terms = [0.0]
    lt = top
    for i in range(j, n - 1):  # up: t_(i+1) = t_i h / (nu_i + 1)
        lt += lh - math.log(i + off + 1.0)
        if lt < floor:
            break
        terms.append(lt - top)
    lt = top
    for i in range(j, 0, -1):  # down: t_(i-1) = t_i nu_i / h
        lt += math.log(i + off) - lh
        if lt < floor:
            break
        terms.append(lt - top)
    lsum = top + math.log(math.fsum(math.exp(t) for t in terms))
    hi, lo = (ls, lsum) if ls > lsum else (lsum, ls)
    return hi + math.log1p(math.exp(lo - hi)) if lo > -math.inf else hi


def _sf_int(x: float, k: int) -> float:
    if math.isnan(x):
        return math.nan
    if 0.5 * x <= 0.0:  # (x <= 0, or so small that x / 2 underflows)
        return 1.0
    if math.isinf(x):
        return 0.0
    return min(1.0, math.exp(_log_sf_int(x, k)))


def _log_pdf_int(x: float, k: int) -> float:
    """log of chi-square(k)'s density at x > 0: ``log(t / 2)`` of the term ``t`` at ``nu = k/2 - 1``."""
    if k <= 2:
        a = 0.5 * k
        return (a - 1.0) * math.log(x) - 0.5 * x - a * math.log(2.0) - math.lgamma(a)
    return _log_term(0.5 * k - 1.0, 0.5 * x) - math.log(2.0)


def _ppf_int(p: float, k: int) -> float:
    """The x with P(X <= x) = p, X ~ chi-square(k), 1/2 <= p <= 1: Newton's steps on log P(X >= x) =
    log(1 - p), kept in a bracket (halved where a step leaves it)."""
    if p == 1.0:
        return math.inf
    target = math.log1p(-p)
    lo, hi = 0.0, float(k) + 10.0 * math.sqrt(2.0 * k) + 50.0
    while _log_sf_int(hi, k) > target:
        lo, hi = hi, 2.0 * hi
    x = 0.5 * (lo + hi) if lo > 0.0 else min(float(k), 0.5 * hi)
    for _ in range(200):
        lsf = _log_sf_int(x, k)
        g = lsf - target
        if g > 0.0:
            lo = x
        else:
            hi = x
        # d/dx log sf = -pdf / sf
        slope = math.exp(_log_pdf_int(x, k) - lsf)
        xn = x + g / slope if slope > 0.0 else math.nan
        if not lo < xn < hi:  # (NaN too: bisect)
            xn = 0.5 * (lo + hi)
        if abs(xn - x) <= PPF_XTOL * x or hi - lo <= PPF_XTOL * hi:
            return xn
        x = xn
    return x


def chi2_sf(x, dof):
    """``P(X >= x)`` for ``X ~ chi-square(dof)``; equals ``scipy.stats.chi2.sf(x, dof)`` (to 1e-11
    relative). Broadcast over ``x`` and ``dof``."""
    x, dof = np.broadcast_arrays(np.asarray(x, float), np.asarray(dof, float))
    if _fast(dof, x.size):
        return np.array([_sf_int(a, int(k)) for a, k in zip(x.ravel().tolist(), dof.ravel().tolist())]
                        ).reshape(x.shape)[()]  # (a numpy scalar for scalars, as scipy's)
    from scipy.special import chdtrc

    return chdtrc(dof, x)


def chi2_ppf(p, dof):
    """The ``p`` quantile of chi-square(dof); equals ``scipy.stats.chi2.ppf(p, dof)`` (to 1e-12
    relative). Broadcast over ``p`` and ``dof``. (The closed forms for ``p >= 1/2`` only: below, the
    tail is 1 less a small number, which a sum of positive terms does not resolve.)"""
    p, dof = np.broadcast_arrays(np.asarray(p, float), np.asarray(dof, float))
    if _fast(dof, p.size) and bool(np.all((p >= 0.5) & (p <= 1.0))):
        return np.array([_ppf_int(a, int(k)) for a, k in zip(p.ravel().tolist(), dof.ravel().tolist())]
                        ).reshape(p.shape)[()]
    from scipy.special import gammaincinv

    return 2.0 * gammaincinv(0.5 * dof, p)
