"""The chi-square distribution's tail and quantile.

``scipy.stats`` costs 0.3 s to import and ``scipy.special`` 0.2-0.25 s, more
than the rest of ``basecal run``'s start-up; ``basecal run`` asks for a
handful of values at small integer degrees of freedom (its consistency
checks: 3 and 6; the collinearity screen: 2 N - 2 and so on). Those take
the closed forms in Python floats (exact series, no import): for an integer
``k`` the tail of chi-square(k) at ``x`` is, with ``h = x / 2``,

* ``k`` even: ``exp(-h) sum_{i < k/2} h^i / i!``;
* ``k`` odd: ``erfc(sqrt(h)) + exp(-h) sum_{i < (k-1)/2} h^(i+1/2) / Gamma(i + 3/2)``,

every term positive (no cancellation: relative accuracy ~1e-15 k); the
quantile is the root of the log tail, by Newton's steps kept in a bracket.
Anything else (many values, other degrees of freedom) is scipy's
``chdtrc`` and ``gammaincinv``; both agree to 1e-12 relative (tested).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["chi2_sf", "chi2_ppf"]

#: At most this many values, at integer degrees of freedom up to FAST_MAX_DOF: the closed forms.
FAST_MAX_VALUES = 64
FAST_MAX_DOF = 2000


def _fast(dof: np.ndarray, size: int) -> bool:
    if size > FAST_MAX_VALUES:
        return False
    k = dof.ravel()
    return bool(np.all((k >= 1) & (k <= FAST_MAX_DOF) & (k == np.round(k))))


def _log_sf_int(x: float, k: int) -> float:
    """log P(X >= x), X ~ chi-square(k), k a positive integer (x > 0, finite)."""
    h = 0.5 * x
    lh = math.log(h)
    if k % 2 == 0:
        lt, n, start = -h, k // 2, 0.0  # log of the i = 0 term, the terms, the erfc part
        first = 1.0  # i! = Gamma(i + 1)
    else:
        lt, n = -h + 0.5 * lh - math.lgamma(1.5), (k - 1) // 2
        start = math.erfc(math.sqrt(h))
        first = 1.5
    # the sum of exp(lt_i), lt_{i+1} = lt_i + log h - log(i + first): scaled by its largest term
    terms = []
    for i in range(n):
        terms.append(lt)
        lt += lh - math.log(i + first)
    ls = math.log(start) if start > 0.0 else -math.inf
    if not terms:
        return ls
    top = max(terms)
    lsum = top + math.log(math.fsum(math.exp(t - top) for t in terms))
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
    a = 0.5 * k
    return (a - 1.0) * math.log(x) - 0.5 * x - a * math.log(2.0) - math.lgamma(a)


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
        g = _log_sf_int(x, k) - target
        if g > 0.0:
            lo = x
        else:
            hi = x
        # d/dx log sf = -pdf / sf
        step = g / math.exp(_log_pdf_int(x, k) - _log_sf_int(x, k))
        xn = x + step
        if not lo < xn < hi:
            xn = 0.5 * (lo + hi)
        if abs(xn - x) <= 1e-15 * x or hi - lo <= 1e-15 * hi:
            return xn
        x = xn
    return x


def chi2_sf(x, dof):
    """``P(X >= x)`` for ``X ~ chi-square(dof)``; equals ``scipy.stats.chi2.sf(x, dof)`` (to 1e-12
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
