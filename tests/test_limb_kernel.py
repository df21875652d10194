"""The limb fit's compiled kernel (pipeline.vision.limb_kernel): its model rows' derivatives against
finite differences, the ahead-of-time build against the JIT of the same source, the fall-back to the
JIT when the built module is stale, and non-finite input refused, not crashed on."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from aot_helpers import built, load_file

import pipeline.vision.blobs as B
import pipeline.vision.limb as L

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"

#: central differences of the model rows against the kernel's chain rule, relative to the largest
#: derivative: steps of FD_STEP px (five of the table's nodes at sigma 0.5 px: the bases are interpolated
#: linearly, their derivatives from a table of their own, which agree only over several nodes)
FD_STEP = 1e-2
FD_RTOL = 3e-3
#: the ahead-of-time build against the JIT of the same source (the same arithmetic; rounding only)
AOT_RTOL = 1e-9


@pytest.fixture(scope="module")
def fit_calls():
    """The limb fits (their arguments) that extracting three demo images makes."""
    calls = []
    orig = L._limb_fit

    def spy(*a, **k):
        calls.append((a, k))
        return orig(*a, **k)

    paths = sorted((DEMO / "actual").glob("*.png"))[:3]
    L._limb_fit = spy
    try:
        for p in paths:
            B.extract_blob(cv2.imread(str(p), cv2.IMREAD_UNCHANGED))
    finally:
        L._limb_fit = orig
    assert calls, "the demo images made no limb fit"
    return calls


def _shaded_call(fit_calls):
    for a, k in fit_calls:
        if len(a[3]) > 1:
            return a, k
    pytest.fail("no shaded limb fit among the demo images")


def _rows(data, q, sig, terms):
    from pipeline.vision.limb_kernel import _evaluate

    nb, jrow, hrow = L._term_rows(terms)
    m, n = len(jrow) + 3, data.X.shape[0]
    Bt, Dd, Ds, dd = np.empty((m, n)), np.empty((m, n)), np.empty((m, n)), np.empty((5, n))
    _evaluate(data.X, data.Y, data.H, data.e, data.inv_area, L._limb_table(), np.asarray(q, float), float(sig),
              nb, jrow, hrow, Bt, Dd, Ds, dd)
    return Bt, Dd, Ds, dd


@pytest.mark.parametrize("which", ["flat", "shaded"])
def test_model_rows_derivatives_match_finite_differences(fit_calls, which):
    """The rows depend on q through the distance d and on sigma directly and through the curvature shift
    (sigma^2 + 1/12) / 2R, R the conic's mean radius: d Bt/d q_k = Dd (d d/d q_k - d shift/d q_k) and
    d Bt/d sigma = Ds - Dd sigma / R, the Jacobian the fit builds. Exact for the flat model; for the
    shaded one only the centre's columns are (the ramp's sphere factor sqrt(1 - d / 2R) moves with R and
    d, not with the shift: approximations the fit's Gauss-Newton matrix makes, ~1 % of a column)."""
    a, _ = fit_calls[0] if which == "flat" else _shaded_call(fit_calls)
    data, q0, sig0, terms = a[0], np.asarray(a[1], float), max(float(a[2]), 0.5), a[3]
    Bt, Dd, Ds, dd = _rows(data, q0, sig0, terms)
    rm = (q0[2] * q0[4] - q0[3] ** 2) ** -0.25
    shift = (sig0**2 + L._VAR_PIX) / (2 * rm)
    drm = -0.25 * rm**5 * np.array([0.0, 0.0, q0[4], -2 * q0[3], q0[2]])
    dshift = -shift / rm * drm
    steps = FD_STEP * np.array([1.0, 1.0, q0[2], q0[2], q0[4]])  # ~FD_STEP px of the edge
    for k in range(5) if which == "flat" else range(2):
        e = np.zeros(5)
        e[k] = steps[k]
        fd = (_rows(data, q0 + e, sig0, terms)[0] - _rows(data, q0 - e, sig0, terms)[0]) / (2 * steps[k])
        an = Dd * (dd[k] - dshift[k])
        rel = np.abs(fd - an).max() / np.abs(an).max()
        assert rel < FD_RTOL, f"q[{k}]: {rel:.2e}"
    if which != "flat":
        return
    h = FD_STEP * sig0
    fd = (_rows(data, q0, sig0 + h, terms)[0] - _rows(data, q0, sig0 - h, terms)[0]) / (2 * h)
    an = Ds - Dd * (sig0 / rm)
    assert np.abs(fd - an).max() / np.abs(an).max() < FD_RTOL


def test_ahead_of_time_build_matches_the_jit(fit_calls, tmp_path):
    """``build`` (what ``make install`` runs) compiles a module that imports without numba and fits
    exactly as the JIT of the same source does, with the source's id."""
    from pipeline.vision import limb_kernel

    limb_kernel.build(tmp_path)
    aot = built(tmp_path, "_limb_aot")
    assert aot.source_id() == L.kernel_source_id() == limb_kernel.source_id()
    table = L._limb_table()
    for a, _ in fit_calls:
        data, q0, sig0, terms = a[:4]
        nb, jrow, hrow = L._term_rows(terms)
        args = (data.X, data.Y, data.z, data.H, data.e, data.inv_area, table, np.array(q0, dtype=np.float64),
                float(sig0), nb, jrow, hrow, 15)
        got, want = aot.limb_fit(*args), limb_kernel.limb_fit(*args)
        assert got.shape == want.shape == (limb_kernel.OUT_HEAD + len(jrow) + 3,)
        np.testing.assert_allclose(got, want, rtol=AOT_RTOL, atol=AOT_RTOL * np.abs(want).max())
        assert want[9] == 0 and 1 <= want[10] <= 15  # status, steps


def test_a_stale_build_falls_back_to_the_jit(fit_calls, monkeypatch):
    a, k = fit_calls[0]
    want = L._limb_fit(*a, **k)
    monkeypatch.setattr(L, "_KERNEL", None)
    monkeypatch.setattr(L, "kernel_source_id", lambda: -1)  # no build was made from this source
    assert L.kernel_kind() == "jit"
    got = L._limb_fit(*a, **k)
    np.testing.assert_allclose(got["q"], want["q"], rtol=AOT_RTOL)
    assert got["steps"] == want["steps"] and got["dof"] == want["dof"]


def test_ids_follow_the_sources(tmp_path):
    """The kernel's id (which an ahead-of-time build must match) and the table's file name follow the
    bytes of the sources they are computed from: any edit of limb_kernel.py or limb_basis.py is a new
    kernel id, of limb_basis.py a new table."""
    import shutil

    from pipeline.vision import limb_basis

    src = Path(limb_basis.__file__).parent
    for name in ("limb_basis.py", "limb_kernel.py"):
        shutil.copy(src / name, tmp_path / name)

    def ids():
        mod = load_file(tmp_path / "limb_basis.py", "limb_basis_copy")
        return mod.kernel_source_id(), mod.table_path().name

    k0, t0 = ids()
    assert (k0, t0) == (L.kernel_source_id(), limb_basis.table_path().name)
    assert isinstance(k0, int) and 0 < k0 < 2**56
    with open(tmp_path / "limb_kernel.py", "a") as fh:
        fh.write("\n# an edit\n")
    k1, t1 = ids()
    assert k1 != k0 and t1 == t0
    with open(tmp_path / "limb_basis.py", "a") as fh:
        fh.write("\n# an edit\n")
    k2, t2 = ids()
    assert k2 not in (k0, k1) and t2 != t0


def test_a_damaged_table_file_is_recomputed(tmp_path):
    from pipeline.vision import limb_basis

    good = limb_basis.write_table(tmp_path)
    assert np.array_equal(limb_basis._load_table(good), limb_basis._limb_table())
    assert [p.name for p in tmp_path.iterdir()] == [good.name]  # no temporary file left
    for data in (b"", b"PK\x03\x04garbage", good.read_bytes()[:1000], b"\x93NUMPY" + b"\x00" * 50):
        bad = tmp_path / "bad.npy"
        bad.write_bytes(data)
        assert limb_basis._load_table(bad) is None
    np.save(tmp_path / "shape.npy", np.zeros((3, 12)))
    assert limb_basis._load_table(tmp_path / "shape.npy") is None


@pytest.mark.parametrize("bad", ["nan_start", "nan_pixels", "zero_sigma"])
def test_non_finite_input_is_refused(fit_calls, bad):
    a, k = fit_calls[0]
    data, q0, sig0, terms = a[:4]
    q0 = np.array(q0, dtype=float)
    if bad == "nan_start":
        q0[0] = np.nan
    elif bad == "nan_pixels":
        z = data.z.copy()
        z[::3] = np.nan
        data = _with_z(data, z)
    else:
        sig0 = 0.0
    try:
        out = L._limb_fit(data, q0, sig0, terms)
    except FloatingPointError:
        return
    # a zero start sigma is raised to the model's least one: a finite fit
    assert bad == "zero_sigma" and np.isfinite(out["q"]).all() and out["sigma"] >= L._SIG_MIN


def _with_z(data, z):
    import copy

    d = copy.copy(data)
    d.z = z
    return d


def test_the_fit_runs_without_loading_numba():
    """With the ahead-of-time module built (``make install``), extracting a blob keeps numba (~0.5 s
    of import) out of the process, as ``basecal run`` needs."""
    import subprocess

    code = ("import sys, cv2, pipeline.vision.blobs as B, pipeline.vision.limb as L\n"
            f"B.extract_blob(cv2.imread({str(sorted((DEMO / 'actual').glob('*.png'))[0])!r}, cv2.IMREAD_UNCHANGED))\n"
            "print(L.kernel_kind(), 'numba' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["ahead-of-time", "False"], (
        out.stdout + out.stderr + "\n(build it: python -m pipeline.vision.limb_kernel, as make install does)")
