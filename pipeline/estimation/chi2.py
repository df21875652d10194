"""The chi-square distribution's tail and quantile, from ``scipy.special`` (``scipy.stats`` costs
0.3 s to import, more than the rest of ``basecal run``'s start-up)."""

from __future__ import annotations

import numpy as np


__all__ = ["chi2_sf", "chi2_ppf"]


def chi2_sf(x, dof):
    """``P(X >= x)`` for ``X ~ chi-square(dof)``; equals ``scipy.stats.chi2.sf(x, dof)``."""
    from scipy.special import chdtrc

    return chdtrc(np.asarray(dof, float), np.asarray(x, float))


def chi2_ppf(p, dof):
    """The ``p`` quantile of chi-square(dof); equals ``scipy.stats.chi2.ppf(p, dof)``."""
    from scipy.special import gammaincinv

    return 2.0 * gammaincinv(0.5 * np.asarray(dof, float), np.asarray(p, float))
