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
    r = 0
    while r < height:
        base = r * (stride + 1) + 1
        ft = raw[base - 1]
        row = out[r]
        first = r == 0
        if (ft == 3 and bpp == 1 and not first and r + 4 <= height and stride >= 4
                and raw[base + stride] == 3 and raw[base + 2 * stride + 1] == 3 and raw[base + 3 * stride + 2] == 3):
            # four Average rows of one-byte pixels at once, each a byte behind the row above it: four
            # independent chains from the left, where one row's loop waits on each byte's sum
            rows4 = out[r:r + 4]
            up = out[r - 1]
            for x in range(3):  # the first steps: row j at column x - j, the left value from memory
                for j in range(x + 1):
                    c = x - j
                    left = np.int64(rows4[j, c - 1]) if c > 0 else np.int64(0)
                    above = np.int64(up[c]) if j == 0 else np.int64(rows4[j - 1, c])
                    rows4[j, c] = (np.int64(raw[base + j * (stride + 1) + c]) + ((left + above) >> 1)) & 255
            r0, r1, r2, r3 = rows4[0], rows4[1], rows4[2], rows4[3]
            b0, b1, b2, b3 = base, base + stride + 1, base + 2 * (stride + 1), base + 3 * (stride + 1)
            a0, a1, a2, a3 = np.int64(r0[2]), np.int64(r1[1]), np.int64(r2[0]), np.int64(0)
            for x in range(3, stride):  # the value above a row's byte is the row above's last one
                n0 = (np.int64(raw[b0 + x]) + ((a0 + np.int64(up[x])) >> 1)) & 255
                n1 = (np.int64(raw[b1 + x - 1]) + ((a1 + a0) >> 1)) & 255
                n2 = (np.int64(raw[b2 + x - 2]) + ((a2 + a1) >> 1)) & 255
                n3 = (np.int64(raw[b3 + x - 3]) + ((a3 + a2) >> 1)) & 255
                r0[x] = n0
                r1[x - 1] = n1
                r2[x - 2] = n2
                r3[x - 3] = n3
                a0, a1, a2, a3 = n0, n1, n2, n3
            for x in range(stride, stride + 3):  # the last steps: the rows still behind
                for j in range(x - stride + 1, 4):
                    c = x - j
                    left = np.int64(rows4[j, c - 1])
                    above = np.int64(rows4[j - 1, c])
                    rows4[j, c] = (np.int64(raw[base + j * (stride + 1) + c]) + ((left + above) >> 1)) & 255
            r += 4
            continue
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
        r += 1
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
