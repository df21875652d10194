"""Kernels compiled ahead of time: the build (numba.pycc, run by ``make install``) and the load.

Two of the pipeline's numba kernels are built into extension modules beside
their sources, each carrying the id of the sources it was built from: the limb
fit (:mod:`pipeline.vision.limb_kernel`, module ``_limb_aot``) and the weighted
ML's terms and the sandwich covariance (:mod:`pipeline.estimation.compiled`,
module ``_ml_aot``). Such a
module imports in well under a millisecond and without numba (whose import
takes ~0.5 s of ``basecal run``'s start); it is used only where its id is the
present sources' (an edit makes the build stale until ``make install`` runs
again), and each caller has its own fallback.

File I/O: :func:`build` writes the module; nothing else here reads or writes.
"""

from __future__ import annotations

import importlib
import os

__all__ = ["build", "load"]


def build(name: str, exports: dict, source_id: int, output_dir) -> str:
    """Compile ``exports`` ahead of time into the extension module ``name`` in ``output_dir``, with a
    function ``source_id()`` returning ``source_id``; returns the folder. Needs a C compiler.

    Parameters
    ----------
    name : str
        The module's name (``"_limb_aot"``).
    exports : dict of str to (str, callable)
        Each exported name's numba signature and Python function.
    source_id : int
        The id of the sources (below 2**63).
    output_dir : str or path
    """
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba.pycc's pending deprecation
        from numba.pycc import CC

    cc = CC(name)
    cc.output_dir = os.fspath(output_dir)
    for export, (signature, fn) in exports.items():
        cc.export(export, signature)(fn)
    exec_ns: dict = {}
    exec(f"def source_id():\n    return {int(source_id)}\n", exec_ns)
    cc.export("source_id", "i8()")(exec_ns["source_id"])
    cc.compile()
    return cc.output_dir


def load(module: str, source_id: int):
    """The built module ``module`` (dotted) where it exists and was built from sources of id
    ``source_id``, else None (missing, unloadable or stale)."""
    try:
        mod = importlib.import_module(module)
    except ImportError:
        return None
    return mod if mod.source_id() == source_id else None
