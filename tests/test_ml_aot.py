"""The ML terms' ahead-of-time kernel (pipeline.estimation.ml_aot): the build, its id, its use and its fallback.

These need the build of ``make install`` (``python -m pipeline.estimation.compiled``) in the checkout,
as ``tests/test_limb_kernel.py`` needs the limb fit's: they fail, by design, where it was not run or is
stale. The terms themselves are checked against numpy's matrix form in ``tests/test_ml.py`` (``FORMS``).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from aot_helpers import built, load_file

from pipeline.estimation import ml_aot
from pipeline.estimation.estimators import estimate_weighted, get_estimator
from pipeline.estimation.ml_solver import MLProblem, ml_terms
from test_ml import anisotropic_problem

#: Estimates through the ahead-of-time kernel against numpy's matrix form (rounding, through a few
#: Levenberg-Marquardt steps).
ESTIMATE_RTOL = 1e-9
ROUNDING = 1e-11


@pytest.fixture
def no_build(monkeypatch):
    """This process as if the build were missing or stale."""
    monkeypatch.setattr(ml_aot, "_AOT", [])
    monkeypatch.setattr(ml_aot, "source_id", lambda: -1)  # no build was made from this source


def test_the_build_is_used_for_single_problems_and_small_batches():
    rng = np.random.default_rng(3)
    T, pp, pa, Cp, Ca = anisotropic_problem(rng, 18)
    assert ml_aot.aot_kernel() is not None, "build it: python -m pipeline.estimation.compiled (make install)"
    assert MLProblem(pp[None], pa[None], Cp[None], Ca[None]).kernel is ml_aot.aot_kernel()
    assert MLProblem(np.stack([pp] * 4), np.stack([pa] * 4), np.stack([Cp] * 4), np.stack([Ca] * 4)).kernel \
        is ml_aot.aot_kernel()
    assert MLProblem(pp[None], pa[None], Cp[None], Ca[None], aot=False).kernel is None
    assert MLProblem(pp[None], pa[None], Cp[None], Ca[None], small=False).kernel is None  # the JIT's


def test_ahead_of_time_build_matches_the_jit(tmp_path):
    """``build`` (what ``make install`` runs) compiles a module with the source's id whose terms and
    sandwich are the JIT's of the same source, to the bit."""
    from pipeline.estimation import compiled

    compiled.build(tmp_path)
    aot = built(tmp_path, "_ml_aot")
    assert aot.source_id() == ml_aot.source_id()
    rng = np.random.default_rng(4)
    T, pp, pa, Cp, Ca = anisotropic_problem(rng, 30)
    mask = np.ones((30, 1))
    mask[5] = 0.0
    for loss, kw in (("linear", {}), ("huber", {"sandwich": True}), ("huber", {"newton": True}),
                     ("cauchy", {"hessian": False})):
        args = (pp[None], pa[None], Cp[None], Ca[None], T[None, :3, :3], T[None, :3, 3], mask, loss, 0.3, True,
                kw.get("newton", False), kw.get("hessian", True), kw.get("sandwich", False))
        got, want = ml_aot.run_terms(aot.ml_terms, *args), compiled.ml_terms_compiled(*args)
        assert len(got) == len(want)
        for a, b in zip(got, want):
            assert (a is None) == (b is None)
            if b is not None:
                np.testing.assert_array_equal(a, b)
    w = rng.uniform(0.5, 1.0, (1, 30))
    # (zero weights: a division by zero, inf and NaN under numpy's error model in both, not an exception)
    for cp, ca, wt in ((Cp[None], Ca[None], None), (None, Ca[None], w), (Cp[None], None, w),
                       (Cp[None], Ca[None], np.zeros((1, 30)))):
        args = (T[None, :3, :3], T[None, :3, 3], pa[None], cp, ca, wt)
        with np.errstate(all="ignore"):
            got, want = ml_aot.run_sandwich(aot.sandwich, *args), compiled.sandwich_compiled(*args)
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a, b)
    assert not np.isfinite(got[0]).all()
    with pytest.raises(ValueError, match="pa"):
        ml_aot.run_sandwich(aot.sandwich, T[None, :3, :3], T[None, :3, 3], pa[None, :, :2], None, None, None)


def test_the_id_follows_the_sources(tmp_path):
    """Any edit of compiled.py (the kernel's source) or ml_aot.py (its signature) is a new id, so that a
    build made before it is not used."""
    for name in ("ml_aot.py", "compiled.py"):
        shutil.copy(Path(ml_aot.__file__).with_name(name), tmp_path / name)

    def sid():
        return load_file(tmp_path / "ml_aot.py", "ml_aot_copy").source_id()

    k0 = sid()
    assert k0 == ml_aot.source_id() and isinstance(k0, int) and 0 < k0 < 2**56
    with open(tmp_path / "compiled.py", "a") as fh:
        fh.write("\n# an edit\n")
    k1 = sid()
    with open(tmp_path / "ml_aot.py", "a") as fh:
        fh.write("\n# an edit\n")
    assert len({k0, k1, sid()}) == 3


def test_a_stale_build_falls_back_to_the_matrix_form(no_build):
    rng = np.random.default_rng(5)
    T, pp, pa, Cp, Ca = anisotropic_problem(rng, 18)
    assert ml_aot.aot_kernel() is None
    prob = MLProblem(pp[None], pa[None], Cp[None], Ca[None])
    assert prob.kernel is None
    cost, g, H, d2, pd = ml_terms(prob, T[None, :3, :3], T[None, :3, 3], np.ones((18, 1)))
    assert pd[0] and np.isfinite(cost[0]) and H.shape == (1, 6, 6)
    with pytest.raises(RuntimeError, match="make install"):
        MLProblem(pp[None], pa[None], Cp[None], Ca[None], aot=True)


@pytest.mark.parametrize("name", ["weighted", "weighted-gaussian", "fused"])
def test_estimates_agree_with_the_matrix_form(name, monkeypatch):
    """The whole estimate (Levenberg-Marquardt, the outlier test, the covariance) through the kernel and
    through numpy's matrix form: the same estimate to rounding, the same pairs rejected."""
    assert ml_aot.aot_kernel() is not None and ml_aot.aot_sandwich() is not None, "build it: make install"
    rng = np.random.default_rng(6)
    T, pp, pa, Cp, Ca = anisotropic_problem(rng, 24)
    pp[3] += 40.0  # an outlier for the robust fits
    est = get_estimator(name)
    opts = {"sensors": np.array(["camera", "encoders"] * 12)} if est.needs_sensors else {}
    built = est.estimate(pp, pa, Cp, Ca, **opts)
    monkeypatch.setattr(ml_aot, "_AOT", [None])
    numpy_form = est.estimate(pp, pa, Cp, Ca, **opts)
    np.testing.assert_allclose(built.T_planned_actual, numpy_form.T_planned_actual, rtol=ESTIMATE_RTOL,
                               atol=ESTIMATE_RTOL)
    np.testing.assert_allclose(built.covariance, numpy_form.covariance, rtol=ESTIMATE_RTOL,
                               atol=ESTIMATE_RTOL * np.abs(numpy_form.covariance).max())
    assert np.array_equal(built.inliers, numpy_form.inliers) and built.converged == numpy_form.converged


def test_single_estimates_do_not_load_numba():
    """With the build, a single weighted estimate keeps numba (~0.5 s of import) out of the process."""
    code = ("import sys, numpy as np\n"
            "from pipeline.estimation.estimators import estimate_weighted\n"
            "from pipeline.estimation.ml_aot import aot_kernel\n"
            "rng = np.random.default_rng(0)\n"
            "pa = rng.normal(size=(12, 3)) * 100\n"
            "C = np.tile(np.eye(3), (12, 1, 1))\n"
            "r = estimate_weighted(pa + 1.0 + rng.normal(size=(12, 3)), pa, C, C)\n"
            "print(aot_kernel() is not None, r.converged, 'numba' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parent.parent)
    assert out.stdout.split() == ["True", "True", "False"], (
        out.stdout + out.stderr + "\n(build it: python -m pipeline.estimation.compiled, as make install does)")


def test_estimate_weighted_is_the_built_path(monkeypatch):
    """The estimators module's entry point reaches the built kernels (not only MLProblem built by hand)."""
    import types

    rng = np.random.default_rng(7)
    T, pp, pa, Cp, Ca = anisotropic_problem(rng, 18)
    calls = {"ml_terms": 0, "sandwich": 0}
    kernel, sandwich = ml_aot.aot_kernel(), ml_aot.aot_sandwich()
    assert kernel is not None and sandwich is not None

    def counting(name, fn):
        def call(*a):
            calls[name] += 1
            return fn(*a)
        return call

    monkeypatch.setattr(ml_aot, "_AOT", [types.SimpleNamespace(ml_terms=counting("ml_terms", kernel),
                                                               sandwich=counting("sandwich", sandwich))])
    assert estimate_weighted(pp, pa, Cp, Ca).converged and calls["ml_terms"] >= 2
    get_estimator("closed-form").estimate(pp, pa, Cp, Ca)
    get_estimator("paper").estimate(pp, pa, Cp, Ca)
    assert calls["sandwich"] == 2


def test_a_build_without_its_sources_is_not_used(monkeypatch):
    """Where the sources cannot be read (nothing to identify the build by), the build is not used: the
    estimate takes numpy's forms rather than failing."""
    def unreadable():
        raise OSError("no compiled.py")

    monkeypatch.setattr(ml_aot, "_AOT", [])
    monkeypatch.setattr(ml_aot, "source_id", unreadable)
    assert ml_aot.aot_kernel() is None and ml_aot.aot_sandwich() is None
    rng = np.random.default_rng(8)
    T, pp, pa, Cp, Ca = anisotropic_problem(rng, 18)
    assert estimate_weighted(pp, pa, Cp, Ca).converged
