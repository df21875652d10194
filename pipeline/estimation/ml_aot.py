"""The estimators' compiled passes as a caller without numba sees them: their arrays, calls and ahead-of-time build.

:mod:`pipeline.estimation.compiled` holds the kernels' source (numba): the
weighted ML's terms and the sandwich covariance of unweighted fits. They are
used two ways:

* compiled by numba's JIT at the first use, for the passes over many problems
  (:func:`pipeline.estimation.compiled.ml_terms_compiled`,
  :func:`~pipeline.estimation.compiled.sandwich_compiled`: batches, which
  import numba anyway);
* compiled ahead of time by ``make install`` (``python -m
  pipeline.estimation.compiled``) into the extension module ``_ml_aot`` beside
  this file, which imports in well under a millisecond and without numba:
  single problems and small batches (:class:`pipeline.estimation.ml_solver.MLProblem`,
  :func:`pipeline.estimation.normal_equations.sandwich_covariance`) use it
  (:func:`aot_kernel`, :func:`aot_sandwich`) where it was built from the
  present sources, and numpy's matrix and moments forms otherwise. One
  weighted-gaussian estimate at 18 pairs: 0.72 ms -> 0.29 ms (three
  evaluations of the terms of ~40 us each in numpy, and the solver's numpy
  calls around them, against a few microseconds compiled).

This module imports only :mod:`pipeline.aot` of the project's (both the
kernel's module and the solver import it). No randomness; file I/O only to read the kernel's
source for its id.
"""

from __future__ import annotations

import numpy as np

__all__ = ["as_kernel_array", "check_shapes", "run_terms", "run_sandwich", "aot_kernel", "aot_sandwich",
           "source_id", "LOSS_CODES", "TERMS_SIGNATURE", "SANDWICH_SIGNATURE"]

#: The robust losses by the code the kernel takes (scipy's names, as ``normal_equations._rho``).
LOSS_CODES = {"linear": 0, "huber": 1, "cauchy": 2}

#: The exported kernel's one signature: ``(R, t, pp, pa, cp, ca, mask, loss, f2, exact, hessian, sandwich,
#: newton, cost, g, H, B, d2, pd)``, every array C-ordered and writable (:func:`as_kernel_array`).
TERMS_SIGNATURE = ("void(f8[:, :, ::1], f8[:, ::1], f8[:, :, ::1], f8[:, :, ::1], f8[:, :, :, ::1], "
                   "f8[:, :, :, ::1], f8[:, ::1], i8, f8, b1, b1, b1, b1, f8[::1], f8[:, ::1], f8[:, :, ::1], "
                   "f8[:, :, ::1], f8[:, ::1], b1[::1])")

#: The sandwich pass's one signature: ``(R, t, pa, cp, ca, w, has_cp, has_ca, has_w, H, meat, cov)``; the
#: points and covariances in any layout (views of a larger array are read in place, not copied), R, t and
#: the outputs C-ordered.
SANDWICH_SIGNATURE = ("void(f8[:, :, ::1], f8[:, ::1], f8[:, :, :], f8[:, :, :, :], f8[:, :, :, :], f8[:, :], "
                      "b1, b1, b1, f8[:, :, ::1], f8[:, :, ::1], f8[:, :, ::1])")

_AOT: list = []  # [the built module or None], once a process


def as_kernel_array(a) -> np.ndarray:
    """``a`` as the kernels take it: C-ordered, writable float64 (a copy only where it is not), so that
    every call has the one compiled signature (numba compiles one a layout and writability)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    return a if a.flags.writeable else a.copy()


def check_shapes(what: str, **shapes) -> None:
    """Raise unless every array has its expected shape (the kernels index without bounds checks)."""
    bad = [f"{name} {got} (expected {want})" for name, (got, want) in shapes.items() if tuple(got) != tuple(want)]
    if bad:
        raise ValueError(f"{what}: " + "; ".join(bad))


def source_id() -> int:
    """The id of the kernel's sources: the sha256 of the bytes of ``compiled.py`` (the kernel) and of this
    module (its signature); any edit, comments included, makes a new id, and an ahead-of-time build of
    another id is not used."""
    import hashlib
    from pathlib import Path

    h = hashlib.sha256()
    for name in ("compiled.py", "ml_aot.py"):
        h.update(Path(__file__).with_name(name).read_bytes())
    return int.from_bytes(h.digest()[:7], "little")


def _built():
    if not _AOT:
        from pipeline.aot import load

        try:
            sid = source_id()
        except OSError:  # no sources to identify the build by (an install without them): not used
            sid = None
        _AOT.append(None if sid is None else load("pipeline.estimation._ml_aot", sid))
    return _AOT[0]


def aot_kernel():
    """The ahead-of-time ML terms (``_ml_aot.ml_terms``) where the module was built from the present
    sources, else None (then the callers use numpy's matrix form, or numba's JIT for many problems)."""
    mod = _built()
    return None if mod is None else mod.ml_terms


def aot_sandwich():
    """The ahead-of-time sandwich pass (``_ml_aot.sandwich``) where the module was built from the present
    sources, else None (then few fits take numpy's moments form)."""
    mod = _built()
    return None if mod is None else mod.sandwich


def run_terms(kernel, pp, pa, cp, ca, R, t, mask, loss: str, f2: float, exact: bool, newton: bool, hessian: bool,
              sandwich: bool):
    """:func:`pipeline.estimation.ml_solver.ml_terms` of M problems by ``kernel`` (the JIT's or the
    ahead-of-time build's), one pass over each problem's points.

    Parameters
    ----------
    kernel : callable
        Of :data:`TERMS_SIGNATURE`.
    pp, pa : (M, N, 3) float, mm
    cp, ca : (M, N, 3, 3) float, mm^2
        Symmetrised on the fly (``0.5 (C_ij + C_ji)`` off the diagonal).
    R : (M, 3, 3), t : (M, 3)
    mask : (N, M) float
    loss, f2, exact, newton, hessian, sandwich
        As in ``ml_terms``.

    Returns
    -------
    As ``ml_terms``: ``cost (M,), g (M, 6), H (M, 6, 6) or None, d2 (N, M), pd (M,)``, and with
    ``sandwich`` (and ``hessian``) ``B (M, 6, 6)``.
    """
    try:
        code = LOSS_CODES[loss]
    except KeyError:
        raise ValueError(f"loss must be one of {tuple(LOSS_CODES)}, got {loss!r}") from None
    pp, pa, cp, ca, R, t, mask = (as_kernel_array(a) for a in (pp, pa, cp, ca, R, t, mask))
    M, N = pp.shape[:2]
    check_shapes("ml_terms (compiled)", pp=(pp.shape, (M, N, 3)), pa=(pa.shape, (M, N, 3)),
                 cp=(cp.shape, (M, N, 3, 3)), ca=(ca.shape, (M, N, 3, 3)), R=(R.shape, (M, 3, 3)),
                 t=(t.shape, (M, 3)), mask=(mask.shape, (N, M)))
    cost, g, d2, pd = np.empty(M), np.empty((M, 6)), np.empty((N, M)), np.empty(M, dtype=np.bool_)
    H = np.empty((M if hessian else 0, 6, 6))
    B = np.empty((M if hessian and sandwich else 0, 6, 6))
    kernel(R, t, pp, pa, cp, ca, mask, code, float(f2), bool(exact), bool(hessian), bool(sandwich), bool(newton),
           cost, g, H, B, d2, pd)
    if not hessian:
        return cost, g, None, d2, pd
    if sandwich:
        return cost, g, H, d2, pd, B
    return cost, g, H, d2, pd


def _readable(a) -> np.ndarray:
    """``a`` as the sandwich pass reads it: float64 in any layout, writable (a copy only of a read-only or
    broadcast array)."""
    a = np.asarray(a, dtype=np.float64)
    return a if a.flags.writeable else a.copy()


def run_sandwich(kernel, R, t, pa, cp, ca, w):
    """The sandwich covariance ``H^-1 (sum w^2 J^T S J) H^-1`` and ``H = sum w J^T J`` (``S = cp + R ca R^T``,
    ``J = [-I, skew(q)]``, ``q = R pa + t``) of M fits by ``kernel`` (the JIT's or the ahead-of-time build's),
    one pass over each one's points: :func:`pipeline.estimation.normal_equations.sandwich_covariance`.

    Parameters
    ----------
    kernel : callable
        Of :data:`SANDWICH_SIGNATURE`.
    R : (M, 3, 3), t : (M, 3)
    pa : (M, N, 3) float, mm
    cp, ca : (M, N, 3, 3) float, mm^2 (or broadcastable to it), or None (exact)
    w : (M, N) float or None (1)

    Returns
    -------
    cov, H : (M, 6, 6) float
    """
    pa = _readable(pa)
    M, N = pa.shape[:2]
    empty = np.zeros((1, 1, 3, 3))

    def full(C, shape):  # (a broadcast view is read-only: copied; an array of the full shape is read in place)
        if C is None:
            return empty
        C = np.asarray(C, dtype=np.float64)
        return _readable(C if C.shape == shape else np.broadcast_to(C, shape))

    R, t = as_kernel_array(R), as_kernel_array(t)
    check_shapes("sandwich_covariance (compiled)", pa=(pa.shape, (M, N, 3)), R=(R.shape, (M, 3, 3)),
                 t=(t.shape, (M, 3)))
    H, meat, cov = np.empty((M, 6, 6)), np.empty((M, 6, 6)), np.empty((M, 6, 6))
    kernel(R, t, pa, full(cp, (M, N, 3, 3)), full(ca, (M, N, 3, 3)), np.zeros((1, 1)) if w is None else full(w, (M, N)),
           cp is not None, ca is not None, w is not None, H, meat, cov)
    return cov, H
