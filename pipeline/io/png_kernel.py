"""PNG scanline unfiltering, compiled ahead of time (numba.pycc; see :mod:`pipeline.io.png`).

:func:`unfilter` undoes the five filters of PNG's filter method 0 (None, Sub,
Up, Average, Paeth; PNG specification, 2nd edition, section 9) on the inflated
image data of a non-interlaced image of 8 or 16 bits a sample: each scanline
is its filter byte and ``stride`` filtered bytes, ``bpp`` bytes a pixel.
Average and Sub carry a dependency from pixel to pixel along the row, which is
why numpy cannot do them and libpng spends most of its non-inflate time there;
here the running left value stays in a register where a pixel is one byte.

``python -m pipeline.io.png_kernel`` (run by ``make install``) builds the
extension module ``_png_aot`` beside this file, tagged with :func:`source_id`
(:mod:`pipeline.aot`); :mod:`pipeline.io.png` uses it only where the tag is
this source's, and OpenCV's decoder otherwise. This module is imported only to
build or test (it is plain Python: the build compiles it); no randomness; file
I/O only in :func:`build` and :func:`source_id`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["unfilter", "source_id", "build", "SIGNATURE"]

#: The exported signature: ``(raw, height, stride, bpp, out) -> ok``; raw has ``height * (stride + 1)``
#: bytes, out is ``(height, stride)`` (the caller checks both: the build indexes without bounds checks).
SIGNATURE = "b1(u1[::1], i8, i8, i8, u1[:, ::1])"


def unfilter(raw, height, stride, bpp, out):
    """Undo the scanline filters of ``raw`` into ``out``.

    Parameters
    ----------
    raw : (height * (stride + 1),) uint8
        The inflated image data: each row's filter type (0-4) then its ``stride`` filtered bytes.
    height, stride, bpp : int
        Rows, bytes a row, bytes a pixel (1-8).
    out : (height, stride) uint8
        Written with the unfiltered rows (bytes as stored: 16-bit samples big-endian).

    Returns
    -------
    ok : bool
        False where a row's filter type is not 0-4 (``out`` is then partly written).
    """
    for r in range(height):
        base = r * (stride + 1) + 1
        ft = raw[base - 1]
        row = out[r]
        first = r == 0
        prev = out[r - 1] if r > 0 else out[r]  # read only where first is False
        if ft == 0 or (ft == 2 and first):
            for x in range(stride):
                row[x] = raw[base + x]
        elif ft == 1:
            if bpp == 1:
                a = np.int64(0)
                for x in range(stride):
                    a = (np.int64(raw[base + x]) + a) & 255
                    row[x] = a
            else:
                for x in range(bpp):
                    row[x] = raw[base + x]
                for x in range(bpp, stride):
                    row[x] = (np.int64(raw[base + x]) + np.int64(row[x - bpp])) & 255
        elif ft == 2:
            for x in range(stride):
                row[x] = (np.int64(raw[base + x]) + np.int64(prev[x])) & 255
        elif ft == 3:
            if bpp == 1:
                a = np.int64(0)
                if first:
                    for x in range(stride):
                        a = (np.int64(raw[base + x]) + (a >> 1)) & 255
                        row[x] = a
                else:
                    for x in range(stride):
                        a = (np.int64(raw[base + x]) + ((a + np.int64(prev[x])) >> 1)) & 255
                        row[x] = a
            else:
                for x in range(stride):
                    left = np.int64(row[x - bpp]) if x >= bpp else np.int64(0)
                    up = np.int64(0) if first else np.int64(prev[x])
                    row[x] = (np.int64(raw[base + x]) + ((left + up) >> 1)) & 255
        elif ft == 4:
            for x in range(stride):
                a = np.int64(row[x - bpp]) if x >= bpp else np.int64(0)
                b = np.int64(0) if first else np.int64(prev[x])
                c = np.int64(prev[x - bpp]) if (x >= bpp and not first) else np.int64(0)
                p = a + b - c
                pa = abs(p - a)
                pb = abs(p - b)
                pc = abs(p - c)
                if pa <= pb and pa <= pc:
                    pred = a
                elif pb <= pc:
                    pred = b
                else:
                    pred = c
                row[x] = (np.int64(raw[base + x]) + pred) & 255
        else:
            return False
    return True


def source_id() -> int:
    """The id of this source (the sha256 of its bytes): an ahead-of-time build of another id is not used."""
    import hashlib
    from pathlib import Path

    return int.from_bytes(hashlib.sha256(Path(__file__).read_bytes()).digest()[:7], "little")


def build(output_dir=None) -> str:
    """Compile :func:`unfilter` ahead of time into the extension module ``_png_aot`` (beside this file, or
    in ``output_dir``) with its :func:`source_id` (:func:`pipeline.aot.build`); returns the folder.
    Needs a C compiler."""
    import os

    from pipeline.aot import build as build_module

    return build_module("_png_aot", {"unfilter": (SIGNATURE, unfilter)}, source_id(),
                        output_dir if output_dir is not None else os.path.dirname(os.path.abspath(__file__)))


if __name__ == "__main__":
    import sys

    print(build(sys.argv[1] if len(sys.argv) > 1 else None))
