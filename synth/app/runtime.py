"""Process-wide settings of basecal's applications (the command line and the benchmarks).

**The C allocator keeps freed memory.** A folder's extraction allocates and
frees the same few full-frame buffers for every image (the grey image, its
background, their difference, masks: 0.3-1.2 MB each at 640 x 480). glibc's
``malloc`` gives them back to the kernel when they are freed (they are
``mmap``-ed, or the heap's top is trimmed) and the next image faults every
page in again: about a fifth of the extraction's CPU time on a 2-core machine
(``benchmarks/bench_blobs.py``: 10.3-11.9 -> 8.3-8.6 ms an image, measured with
and without). :func:`retain_freed_memory` raises the thresholds so that freed
memory stays in the process for the next image. The process's peak memory is
unchanged (what is kept was in use a moment before; ``bench_scaling`` quotes it).

It is a setting of the process, not of a library call: ``basecal`` sets it when
it starts (forked workers inherit it); a program that calls the pipeline as a
library may call it too. Elsewhere than on Linux with glibc it does nothing.
The accuracy report's dask workers are spawned, not forked: they get the same
idea through glibc's environment variables (``synth.accuracy.montecarlo``).
"""

from __future__ import annotations

import sys

#: ``mallopt`` parameters (glibc's malloc.h) and the values set: freed memory at the heap's top is kept up to
#: the trim threshold, the heap grows by the top pad at a time, and blocks below the mmap threshold (at most
#: 32 MiB in glibc) come from the heap rather than from their own mappings.
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
TRIM_THRESHOLD_BYTES = 256 << 20
TOP_PAD_BYTES = 64 << 20
MMAP_THRESHOLD_BYTES = 32 << 20

_DONE: bool | None = None


def retain_freed_memory() -> bool:
    """Make the C allocator keep freed memory for reuse (see the module notes); once a process.

    Returns
    -------
    bool
        Whether the settings took (False where the C library has no ``mallopt``, as
        outside Linux and glibc).
    """
    global _DONE
    if _DONE is None:
        _DONE = False
        if sys.platform.startswith("linux"):
            import ctypes

            try:
                mallopt = ctypes.CDLL(None).mallopt
            except (OSError, AttributeError):
                return False
            mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
            _DONE = all(mallopt(p, v) == 1 for p, v in ((M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES),
                                                        (M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES),
                                                        (M_TOP_PAD, TOP_PAD_BYTES)))
    return _DONE
