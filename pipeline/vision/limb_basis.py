"""The limb model's unit-blurred bases: their constants, their series, their table (see
:mod:`pipeline.vision.limb`), and the id of the compiled kernel's source.

Shared by :mod:`pipeline.vision.limb` (the fit's set-up and model choice) and
:mod:`pipeline.vision.limb_kernel` (the compiled fit), which import it and not
each other at their tops. Pure numpy (scipy's special functions where the
table is built); no file I/O but the kernel source's bytes read for its id.
"""

from __future__ import annotations

import math

import numpy as np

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
_VAR_PIX = 1.0 / 12.0  # variance of a pixel's box along any direction
_SIG_MIN = 0.02  # least PSF sigma of the model, px


def _asymptotic_terms(u):
    """G2_0, G2_1, G2_2, G1_0, G1_1, G1_2 for u >= 10 (series, 1e-9 relative), as a tuple; ``u`` a
    float or an array (the compiled kernel's lookup compiles this same function)."""
    u2 = u * u
    r = np.sqrt(u)
    iu2 = 1.0 / u2
    g1_half = (2.0 / 3.0) * u * r * (1.0 + 3.0 / 8.0 * iu2 + 9.0 / 128.0 * iu2 * iu2)
    g2_half = (4.0 / 15.0) * u2 * r * (1.0 + 15.0 / 8.0 * iu2 - 15.0 / 128.0 * iu2 * iu2)
    half = 0.5 * (u2 + 1.0)
    return (half, g2_half, (u2 * u + 3.0 * u) / 6.0, u, g1_half, half)


def _limb_asymptotic(u: np.ndarray) -> np.ndarray:
    """:func:`_asymptotic_terms` of an array: shape u.shape + (6,)."""
    return np.stack(_asymptotic_terms(u), axis=-1)


_TAB_ROWS = _TAB_NM + int(round((_TAB_U1 - _TAB_UM) / _TAB_DU2)) + 1


def _compute_table() -> np.ndarray:
    """The table of :func:`_limb_table`, computed (scipy's special functions: ~0.25 s to import, ~0.05 s)."""
    from scipy.special import gamma, ndtr, pbdv

    u = np.concatenate([_TAB_U0 + _TAB_DU * np.arange(_TAB_NM), _TAB_UM + _TAB_DU2 * np.arange(_TAB_ROWS - _TAB_NM)])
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
    return np.ascontiguousarray(np.hstack([tab, step]))


def _source_digest(*names: str) -> bytes:
    """sha256 of source files beside this one (their bytes: any edit, comments included, makes a new id)."""
    import hashlib
    from pathlib import Path

    h = hashlib.sha256()
    for name in names:
        h.update(Path(__file__).with_name(name).read_bytes())
    return h.digest()


def table_path(directory=None):
    """Where an install keeps the computed table (:func:`write_table`): a file named by the id of this
    module's source (which computes it), beside this module or in ``directory``."""
    from pathlib import Path

    name = f"_limb_table-{_source_digest('limb_basis.py')[:8].hex()}.npy"
    return (Path(directory) if directory is not None else Path(__file__).parent) / name


def write_table(directory=None):
    """Compute the table and write it where :func:`_limb_table` looks (``make install`` does, with the
    compiled kernel), replacing any other version's; returns the path. Written whole (flushed to disk,
    then renamed into place) or not at all."""
    import os

    path = table_path(directory)
    tab = _compute_table()
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            np.save(fh, tab, allow_pickle=False)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    for old in path.parent.glob("_limb_table-*.npy"):
        if old != path:
            old.unlink(missing_ok=True)
    return path


def _load_table(path) -> np.ndarray | None:
    """An install's table, or None where it is missing or not the table (unreadable, empty, of another
    shape, type or layout, not finite): then the caller computes it."""
    try:
        tab = np.load(path, allow_pickle=False)
    except Exception:  # OSError, ValueError, EOFError (empty), zipfile.BadZipFile, ...
        return None
    if not isinstance(tab, np.ndarray):
        return None
    ok = tab.shape == (_TAB_ROWS, 12) and tab.dtype == np.float64 and tab.flags.c_contiguous
    return tab if ok and np.isfinite(tab).all() else None


def _limb_table() -> np.ndarray:
    """Table (n, 12) float64: on each u node G2_0, G2_1, G2_2, G1_0, G1_1, G1_2, then their
    steps to the next node (1.9 MB, once a process). A node's twelve numbers are contiguous
    (96 bytes), so that a lookup reads one or two cache lines. Read from the install's copy
    (:func:`write_table`; 2 ms) where it was written from this source, else computed (0.3 s,
    scipy's special functions imported)."""
    global _TAB
    if _TAB is None:
        tab = _load_table(table_path())
        _TAB = tab if tab is not None else _compute_table()
    return _TAB


def build_tables() -> None:
    """Build (or read) the edge fit's tables now rather than at the first image (once a
    process): a caller that forks workers calls it first, so that they share them."""
    _limb_table()


def kernel_source_id() -> int:
    """The id of the limb kernel's sources: ``limb_kernel.py`` and this module, whose constants and
    series it compiles in (their bytes); an ahead-of-time build of another id is not used."""
    return int.from_bytes(_source_digest("limb_kernel.py", "limb_basis.py")[:7], "little")
