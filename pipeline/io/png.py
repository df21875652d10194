"""The plain PNG's fast decode: chunks and CRCs read here, libdeflate's inflate, a compiled unfilter.

OpenCV decodes a 640 x 480 8-bit grey PNG in ~2.6 ms on this project's
machine: libpng inflates with zlib (~1.2 ms of it) and unfilters byte by byte.
libdeflate inflates the same data in ~0.66 ms (it decodes a whole buffer at
once, into an output of the exact size the header gives), and
:mod:`pipeline.io.png_kernel`'s unfilter, compiled ahead of time, takes
~0.37 ms: with the chunk walk and every chunk's CRC, ~1.3 ms an image.

:func:`decode_png` takes only the PNGs it decodes exactly as
``cv2.imdecode(data, IMREAD_UNCHANGED)`` does (tested pixel for pixel against
it): non-interlaced grey, RGB or RGBA of 8 or 16 bits a sample, whose chunks
are all of :data:`PLAIN_CHUNKS` (none that changes what OpenCV returns, such
as ``tRNS``), every CRC right, the image data inflating to exactly the
header's size, every filter type 0-4, nothing after ``IEND``. For any other
file, a damaged one included, it returns None and the caller decodes with
OpenCV (which also words the refusal): the fast path never refuses nor
accepts anything OpenCV's path would not.

Pure functions on bytes; no file I/O, no randomness.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

__all__ = ["decode_png", "fast_path_available", "prepare_decoder", "PLAIN_CHUNKS"]

#: The chunks a file may hold for the fast path: the critical ones of a palette-free image, and
#: ancillary ones that OpenCV's decoder does not apply to the pixels (text, time, pixel size).
PLAIN_CHUNKS = frozenset({b"IHDR", b"IDAT", b"IEND", b"tEXt", b"zTXt", b"iTXt", b"tIME", b"pHYs"})

#: Channels by PNG colour type, for the types the fast path takes (grey, RGB, RGBA).
_CHANNELS = {0: 1, 2: 3, 6: 4}
_MAGIC = b"\x89PNG\r\n\x1a\n"
#: Most bytes deflate can expand one input byte into (its ratio is bounded near 1032): a header
#: declaring more is not allocated for here.
_MAX_DEFLATE_RATIO = 1100

_UNFILTER: list = []  # [the built unfilter or None], once a process
_INFLATE: list = []  # [libdeflate's zlib_decompress, or zlib's in its place]


def _unfilter():
    if not _UNFILTER:
        from pipeline.aot import load
        from pipeline.io.png_kernel import source_id

        mod = load("pipeline.io._png_aot", source_id())
        _UNFILTER.append(None if mod is None else mod.unfilter)
    return _UNFILTER[0]


def _inflate():
    if _INFLATE:
        return _INFLATE[0]
    try:
        from deflate import zlib_decompress  # libdeflate
    except ImportError:  # pragma: no cover - a dependency; zlib's result is the same, slower
        def zlib_decompress(data, size):
            out = zlib.decompress(data)
            if len(out) != size:
                raise ValueError("inflated size")
            return out
    _INFLATE.append(zlib_decompress)
    return zlib_decompress


def fast_path_available() -> bool:
    """Whether this process decodes plain PNGs here (the unfilter was built from the present source:
    ``make install``), rather than all through OpenCV."""
    return _unfilter() is not None


def prepare_decoder() -> None:
    """Load the fast path's parts now (the built unfilter, libdeflate), as the first decode would:
    done once before worker processes fork, so that they share them."""
    _unfilter()
    _inflate()


def decode_png(data: bytes) -> np.ndarray | None:
    """The pixels of a plain PNG, as OpenCV's ``IMREAD_UNCHANGED`` gives them, or None.

    Parameters
    ----------
    data : bytes
        A whole PNG file.

    Returns
    -------
    img : (H, W) or (H, W, 3) or (H, W, 4) uint8 or uint16, or None
        Grey, BGR or BGRA (OpenCV's channel order), 16-bit samples in native order; None where the
        file is not one this path takes (see the module's docstring) or the unfilter is not built:
        the caller decodes it with OpenCV.
    """
    unfilter = _unfilter()
    if unfilter is None or not data.startswith(_MAGIC):
        return None
    view = memoryview(data)
    n = len(data)
    pos = 8
    header = None
    idat = []
    ended = False
    while pos + 12 <= n:
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        if end > n or kind not in PLAIN_CHUNKS:
            return None
        (crc,) = struct.unpack_from(">I", data, end - 4)
        if zlib.crc32(view[pos + 4:end - 4]) != crc:
            return None
        if kind == b"IHDR":
            if header is not None or pos != 8 or length != 13:
                return None
            header = struct.unpack_from(">IIBBBBB", data, pos + 8)
        elif header is None:
            return None
        elif kind == b"IDAT":
            idat.append(view[pos + 8:end - 4])
        elif kind == b"IEND":
            ended = end == n
            break
        pos = end
    if not ended or not idat:
        return None
    w, h, depth, colour, compression, filtering, interlace = header
    if depth not in (8, 16) or colour not in _CHANNELS or compression or filtering or interlace or not w or not h:
        return None
    channels = _CHANNELS[colour]
    bpp = channels * depth // 8
    stride = w * bpp
    size = h * (stride + 1)
    z = b"".join(idat)
    if size > _MAX_DEFLATE_RATIO * len(z) + 64:
        return None
    try:
        raw = _inflate()(z, size)
    except Exception:  # noqa: BLE001 - libdeflate's DeflateError: bad data or another size
        return None
    if len(raw) != size:
        return None
    rows = np.empty((h, stride), np.uint8)
    if not unfilter(np.frombuffer(raw, np.uint8), h, stride, bpp, rows):
        return None
    img = rows.view(">u2").astype(np.uint16) if depth == 16 else rows
    img = img.reshape(h, w, channels)
    if channels == 1:
        return img.reshape(h, w)
    order = [2, 1, 0] if channels == 3 else [2, 1, 0, 3]
    return np.ascontiguousarray(img[:, :, order])
