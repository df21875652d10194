"""The chi-square tail and quantile (pipeline.estimation.chi2): the closed forms against scipy's special
functions over degrees of freedom 1 to FAST_MAX_DOF (100,000), the edges, and the hand-over to scipy; no import of scipy
for the values basecal run asks for."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cli_helpers import packages_loaded_by
from scipy.special import chdtrc, gammaincinv

from pipeline.estimation.chi2 import FAST_MAX_DOF, FAST_MAX_VALUES, chi2_ppf, chi2_sf

#: the closed forms against scipy's chdtrc and gammaincinv (ours ~1e-13 at any k; scipy's chdtrc ~2e-12 off
#: at a few thousand dof, against mpmath)
SF_RTOL = 1e-11
PPF_RTOL = 1e-12
DOFS = list(range(1, 40)) + [41, 97, 100, 199, 294, 500, 999, 1000, 1999, 2994, 9999, 14994, 49999, FAST_MAX_DOF]


@pytest.mark.parametrize("k", DOFS)
def test_tail_matches_scipy(k):
    xs = np.concatenate([[1e-300, 1e-10, 1e-3, 0.1, 0.5], k * np.array([0.2, 0.5, 0.9, 1.0, 1.1, 1.5, 2.0, 3.0]),
                         [k + 40 * math.sqrt(k) + 100, 1500.0, 2500.0]])
    for x in xs:
        want = chdtrc(k, x)
        got = float(chi2_sf(x, k))
        assert got == pytest.approx(want, rel=SF_RTOL, abs=1e-300), (k, x)


@pytest.mark.parametrize("k", DOFS)
def test_quantile_matches_scipy_and_inverts_the_tail(k):
    for p in (0.5, 0.9, 0.99, 0.999, 0.9999999, 1 - 1e-12):
        x = float(chi2_ppf(p, k))
        assert x == pytest.approx(2 * gammaincinv(0.5 * k, p), rel=PPF_RTOL), (k, p)
        assert float(chi2_sf(x, k)) == pytest.approx(1 - p, rel=1e-9)


def test_edges_and_broadcasting():
    np.testing.assert_array_equal(chi2_sf([np.nan, -1.0, 0.0, 5e-324, np.inf], 3), [np.nan, 1.0, 1.0, 1.0, 0.0])
    assert type(chi2_sf(3.0, 3)) is type(chdtrc(3.0, 3.0)) is np.float64  # a scalar, as scipy's
    assert type(chi2_ppf(0.9, 3)) is np.float64
    assert float(chi2_ppf(1.0, 6)) == math.inf
    out = chi2_sf(np.array([[1.0], [2.0]]), np.array([3, 6]))
    assert out.shape == (2, 2)
    np.testing.assert_allclose(out, chdtrc(np.array([3, 6]), np.array([[1.0], [2.0]])), rtol=SF_RTOL)


def test_outside_the_closed_forms_scipy_answers():
    """Non-integer or large degrees of freedom, many values, lower-tail quantiles: scipy's functions."""
    for x, k in ((3.0, 2.5), (3000.0, FAST_MAX_DOF + 1)):
        assert float(chi2_sf(x, k)) == chdtrc(k, x)
    xs = np.linspace(0.1, 20, FAST_MAX_VALUES + 1)
    np.testing.assert_array_equal(chi2_sf(xs, 6), chdtrc(6, xs))
    for p in (0.0, 1e-12, 0.3):
        assert float(chi2_ppf(p, 6)) == 2 * gammaincinv(3.0, p)


def test_the_values_basecal_run_asks_for_import_no_scipy():
    code = ("from pipeline.estimation.chi2 import chi2_ppf, chi2_sf\n"
            "chi2_ppf(0.999, 6); chi2_ppf(0.999, 3); chi2_ppf(1 - 1e-3, 98); chi2_sf(11.7, 6); "
            "chi2_sf([3.0, 4.0], [94, 96])")
    assert packages_loaded_by(code, ["scipy"]) == []
