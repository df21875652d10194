"""The plain PNG's fast decode (pipeline.io.png): pixel for pixel OpenCV's, and None for all else.

PNGs are written here by an encoder of this file's own (every filter type, row by row, forward:
from the original bytes, so it shares nothing with the unfilter), and by OpenCV and PIL; the
reference is ``cv2.imdecode(data, IMREAD_UNCHANGED)`` (libpng). The fast path needs the build of
``make install`` (``python -m pipeline.io.png_kernel``): these tests fail, by design, without it.
"""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from aot_helpers import built

from pipeline.io import png
from pipeline.io.images import _decode, _ImageProblem

CHANNELS = {0: 1, 2: 3, 6: 4}


def chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def ihdr(w, h, depth, colour, interlace=0) -> bytes:
    return chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, interlace))


def filter_rows(stored: np.ndarray, bpp: int, types) -> bytes:
    """Scanlines of ``stored`` ((H, stride) uint8, bytes as stored), row r filtered by ``types[r]``."""
    h, stride = stored.shape
    x = stored.astype(np.int64)
    out = []
    for r in range(h):
        up = x[r - 1] if r else np.zeros(stride, np.int64)
        left = np.concatenate([np.zeros(bpp, np.int64), x[r, :-bpp]])
        upleft = np.concatenate([np.zeros(bpp, np.int64), up[:-bpp]])
        t = types[r]
        if t == 0:
            pred = np.zeros(stride, np.int64)
        elif t == 1:
            pred = left
        elif t == 2:
            pred = up
        elif t == 3:
            pred = (left + up) // 2
        else:
            p = left + up - upleft
            pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - upleft)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upleft))
        out.append(bytes([t]) + ((x[r] - pred) % 256).astype(np.uint8).tobytes())
    return b"".join(out)


def encode(img: np.ndarray, colour: int, types=None, *, split=1, extra=(), after=(), level=6) -> bytes:
    """A PNG of ``img`` ((H, W) or (H, W, C), uint8 or uint16, RGB(A) order), its rows filtered by
    ``types`` (default: 0-4 in turn), the image data in ``split`` IDAT chunks, ``extra`` chunks
    before them and ``after`` between the last IDAT and IEND."""
    h, w = img.shape[:2]
    depth = 16 if img.dtype == np.uint16 else 8
    stored = img.astype(">u2").view(np.uint8) if depth == 16 else img
    stored = np.ascontiguousarray(stored).reshape(h, -1)
    bpp = CHANNELS[colour] * depth // 8
    types = [r % 5 for r in range(h)] if types is None else types
    z = zlib.compress(filter_rows(stored, bpp, types), level)
    cuts = np.linspace(0, len(z), split + 1).astype(int)
    idat = b"".join(chunk(b"IDAT", z[a:b]) for a, b in zip(cuts[:-1], cuts[1:]))
    return b"\x89PNG\r\n\x1a\n" + ihdr(w, h, depth, colour) + b"".join(extra) + idat + b"".join(after) \
        + chunk(b"IEND", b"")


def reference(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def image(rng, h, w, colour, depth) -> np.ndarray:
    hi = 65536 if depth == 16 else 256
    shape = (h, w) if colour == 0 else (h, w, CHANNELS[colour])
    return rng.integers(0, hi, size=shape).astype(np.uint16 if depth == 16 else np.uint8)


def assert_as_opencv(data: bytes) -> None:
    got = png.decode_png(data)
    want = reference(data)
    assert got is not None, "the fast path refused a plain PNG"
    assert got.dtype == want.dtype and got.shape == want.shape
    assert np.array_equal(got, want)
    assert got.flags.c_contiguous


def test_the_build_is_there():
    assert png.fast_path_available(), "build it: python -m pipeline.io.png_kernel (make install)"


@pytest.mark.parametrize("colour", [0, 2, 6])
@pytest.mark.parametrize("depth", [8, 16])
@pytest.mark.parametrize("size", [(1, 1), (5, 7), (3, 640), (17, 33)])
def test_every_filter_type_kind_and_size_decodes_as_opencv(colour, depth, size):
    rng = np.random.default_rng(hash((colour, depth) + size) % 2**32)
    img = image(rng, *size, colour, depth)
    for types in ([r % 5 for r in range(size[0])], list(rng.integers(0, 5, size[0])),
                  [3] * size[0], [4] * size[0], [1] * size[0], [2] * size[0]):
        assert_as_opencv(encode(img, colour, types))


@pytest.mark.parametrize("first", [0, 1, 2, 3, 4])
def test_the_first_row_reads_zeros_above_it(first):
    """Up, Average and Paeth take the row above the first as zeros; smooth data, where that matters."""
    h, w = 4, 50
    img = (np.add.outer(np.arange(h), np.arange(w)) * 5 % 256).astype(np.uint8)
    assert_as_opencv(encode(img, 0, [first, 3, 4, 1]))
    rgb = np.stack([img, 255 - img, img // 2], axis=-1)
    assert_as_opencv(encode(rgb, 2, [first, 4, 3, 2]))


def test_split_image_data_and_text_chunks():
    rng = np.random.default_rng(1)
    img = image(rng, 40, 30, 2, 8)
    text = chunk(b"tEXt", b"Software\x00basecal test")
    phys = chunk(b"pHYs", struct.pack(">IIB", 2835, 2835, 1))
    for split in (1, 2, 7):
        assert_as_opencv(encode(img, 2, split=split, extra=(text, phys), after=(chunk(b"tIME", bytes(7)),)))
    one = encode(img, 2)
    empty_idat = one.replace(b"IEND", b"IEND")  # an empty IDAT before IEND is legal
    pos = empty_idat.rindex(b"IEND") - 4
    assert_as_opencv(empty_idat[:pos] + chunk(b"IDAT", b"") + empty_idat[pos:])


@pytest.mark.parametrize("level", [0, 1, 9])
def test_opencv_and_pil_files(tmp_path, level):
    rng = np.random.default_rng(level)
    grey = cv2.GaussianBlur(image(rng, 120, 160, 0, 8), (7, 7), 2)
    for img in (grey, cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), (grey.astype(np.uint16) * 257)):
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level])
        assert ok
        assert_as_opencv(buf.tobytes())
    from PIL import Image

    for mode, arr in (("L", grey), ("RGB", np.stack([grey] * 3, -1)), ("RGBA", np.stack([grey] * 4, -1))):
        f = io.BytesIO()
        Image.fromarray(arr, mode).save(f, format="PNG", compress_level=level, optimize=level == 9)
        assert_as_opencv(f.getvalue())


def test_real_dataset_images(tmp_path):
    from synth.generate import GeneratorConfig, generate_to_folder

    root = tmp_path / "ds"
    generate_to_folder(root, GeneratorConfig(n_points=3, seed=2))
    files = sorted(root.rglob("*.png"))
    assert files
    for f in files:
        assert_as_opencv(f.read_bytes())


def _refused(data: bytes) -> None:
    assert png.decode_png(data) is None


def test_what_the_fast_path_leaves_to_opencv():
    rng = np.random.default_rng(5)
    img = image(rng, 6, 9, 0, 8)
    good = encode(img, 0)
    pos_iend = good.rindex(b"IEND") - 4
    # chunks that change what OpenCV returns, or that this path does not read
    _refused(good[:33] + chunk(b"tRNS", b"\x00\x07") + good[33:])
    _refused(good[:33] + chunk(b"gAMA", struct.pack(">I", 45455)) + good[33:])
    _refused(good[:33] + chunk(b"abCd", b"x") + good[33:])
    # other colour types, depths and interlace
    for depth, colour in ((1, 0), (2, 0), (4, 0), (8, 3), (8, 4), (16, 4)):
        _refused(b"\x89PNG\r\n\x1a\n" + ihdr(9, 6, depth, colour) + good[33:])
    _refused(b"\x89PNG\r\n\x1a\n" + ihdr(9, 6, 8, 0, interlace=1) + good[33:])
    # damage: a CRC, truncation, bytes after IEND, no IEND, a filter type beyond 4, a short or long stream
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 1
    _refused(bytes(bad_crc))
    bad_pixel = bytearray(good)
    bad_pixel[45] ^= 0x40  # inside the IDAT's data: its CRC no longer matches
    _refused(bytes(bad_pixel))
    for cut in (8, 20, 33, 40, len(good) - 13, len(good) - 1):
        _refused(good[:cut])
    _refused(good + b"\x00")
    _refused(good[:pos_iend])
    raw = bytearray(filter_rows(img, 1, [0] * 6))
    raw[2 * 10] = 5
    _refused(b"\x89PNG\r\n\x1a\n" + ihdr(9, 6, 8, 0) + chunk(b"IDAT", zlib.compress(bytes(raw))) + chunk(b"IEND", b""))
    for body in (bytes(raw[:-1]), bytes(raw) + b"\x00"):
        _refused(b"\x89PNG\r\n\x1a\n" + ihdr(9, 6, 8, 0) + chunk(b"IDAT", zlib.compress(body)) + chunk(b"IEND", b""))
    _refused(b"\x89PNG\r\n\x1a\n" + ihdr(0, 6, 8, 0) + good[33:])
    _refused(b"\x89PNG\r\n\x1a\n" + ihdr(9, 6, 8, 0) + chunk(b"IEND", b""))  # no image data
    _refused(b"GIF89a" + good[6:])
    # a header declaring far more pixels than the data could inflate to: not allocated for
    _refused(b"\x89PNG\r\n\x1a\n" + ihdr(60000, 60000, 16, 6) + good[33:])


def test_the_reader_decodes_what_the_fast_path_leaves_as_before():
    """``_decode`` (what ``read_image`` calls): plain files by the fast path; a tRNS file by OpenCV, the
    same pixels; a damaged file refused with OpenCV's path's words."""
    rng = np.random.default_rng(6)
    img = image(rng, 6, 9, 2, 8)
    good = encode(img, 2)
    assert np.array_equal(_decode(good, "png"), reference(good))
    trns = good[:33] + chunk(b"tRNS", b"\x00\x01\x00\x02\x00\x03") + good[33:]
    assert png.decode_png(trns) is None
    assert np.array_equal(_decode(trns, "png"), reference(trns))
    bad = bytearray(good)
    bad[45] ^= 0x40
    with pytest.raises(_ImageProblem, match="corrupt"):
        _decode(bytes(bad), "png")


def test_without_the_build_opencv_decodes(monkeypatch):
    monkeypatch.setattr(png, "_UNFILTER", [None])
    assert not png.fast_path_available()
    rng = np.random.default_rng(7)
    good = encode(image(rng, 5, 5, 0, 8), 0)
    assert png.decode_png(good) is None
    assert np.array_equal(_decode(good, "png"), reference(good))


def test_ahead_of_time_build(tmp_path):
    """``build`` (what ``make install`` runs) makes a module of this source's id whose unfilter is the
    loaded one's."""
    from pipeline.io import png_kernel

    png_kernel.build(tmp_path)
    mod = built(tmp_path, "_png_aot")
    assert mod.source_id() == png_kernel.source_id()
    rng = np.random.default_rng(8)
    img = image(rng, 8, 8, 6, 16)
    data = encode(img, 6)
    stride = 8 * 8
    raw = np.frombuffer(zlib.decompress(data[33 + 8:data.rindex(b"IEND") - 8]), np.uint8)
    a, b = np.empty((8, stride), np.uint8), np.empty((8, stride), np.uint8)
    assert mod.unfilter(raw, 8, stride, 8, a) and png._unfilter()(raw, 8, stride, 8, b)
    assert np.array_equal(a, b)
    assert np.array_equal(a.view(">u2").astype(np.uint16).reshape(8, 8, 4)[:, :, [2, 1, 0, 3]], reference(data))


def test_without_libdeflate_zlib_inflates_the_same(monkeypatch):
    """Where the ``deflate`` package cannot be imported, zlib inflates (the same pixels), and a stream
    of another size than the header's is still left to OpenCV."""
    import sys

    monkeypatch.setattr(png, "_INFLATE", [])
    monkeypatch.setitem(sys.modules, "deflate", None)  # import deflate -> ImportError
    rng = np.random.default_rng(9)
    img = image(rng, 12, 10, 2, 16)
    assert_as_opencv(encode(img, 2))
    assert png._INFLATE and png._INFLATE[0].__module__ == png.__name__
    raw = filter_rows(img.astype(">u2").view(np.uint8).reshape(12, -1), 6, [0] * 12)
    short = b"\x89PNG\r\n\x1a\n" + ihdr(10, 12, 16, 2) + chunk(b"IDAT", zlib.compress(raw[:-1])) + chunk(b"IEND", b"")
    _refused(short)
