"""A dataset's image files: reading them within bounds, probing headers, decoding.

What :mod:`pipeline.io.dataset` needs to check and read the images a manifest
references, whether they lie in a folder (:class:`_DiskSource`) or are held in
memory before they are written (:class:`_MemorySource`): a read capped at what
an image of the manifest's size can take (:func:`_read_capped`), the header's
mode and size without decoding the pixels (:func:`_image_header`,
:func:`_probe_image_bytes`), the format from the bytes (:func:`_sniff`), the
decode itself (:func:`_decode`) with libpng's chatter kept off the terminal
(:func:`_c_stderr_captured`). A problem with one image raises
:class:`_ImageProblem`, which the validator turns into a
:class:`pipeline.io.dataset.BadFrameError` naming the file, frame and field.
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
import sys
import warnings
from pathlib import Path
from typing import Mapping

import cv2
import numpy as np

from pipeline.io import limits
from pipeline.io.png import decode_png

try:  # PIL reads headers and checks PNG chunk CRCs without decoding pixels.
    from PIL import Image as _PILImage
except ImportError:  # pragma: no cover - PIL is a dependency of scikit-image
    _PILImage = None

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"
_TIFF_MAGICS = (b"II*\x00", b"MM\x00*")


def _read_capped(p: Path, image_size: tuple[int, int] | None) -> bytes:
    """The bytes of a referenced image file, refusing one too large to be an image of ``image_size``."""
    if not p.exists():
        raise _ImageProblem("no such file")
    if not p.is_file():
        raise _ImageProblem("not a regular file")
    try:
        size = p.stat().st_size
        if image_size is not None and size > limits.image_file_max_bytes(image_size):
            raise _ImageProblem(f"file of {size} bytes is larger than any {image_size[0]}x{image_size[1]} image "
                                f"(at most {limits.image_file_max_bytes(image_size)} bytes); not read")
        return p.read_bytes()
    except OSError as e:
        raise _ImageProblem(f"cannot be read ({e.strerror or e})") from None


class _DiskSource:
    """Referenced files on disk, under ``root``; read-only."""

    def __init__(self, root: Path, check_images: bool) -> None:
        self.root = root
        self.real_root = root.resolve()
        self.check_images = check_images

    def contained(self, rel: str) -> bool:
        try:
            (self.root / rel).resolve().relative_to(self.real_root)
            return True
        except (ValueError, OSError, RuntimeError):  # outside, or a symlink loop
            return False

    def image_size(self, rel: str, expected: tuple[int, int]) -> tuple[int, int]:
        """(width, height) of a referenced image; raises ``_ImageProblem``."""
        return _probe_image_bytes(_read_capped(self.root / rel, expected), expected)

    def urdf_text(self, rel: str) -> bytes:
        p = self.root / rel
        if not p.is_file():
            raise _ImageProblem("no such file" if not p.exists() else "not a regular file")
        try:
            if p.stat().st_size > limits.MAX_MANIFEST_BYTES:
                raise _ImageProblem(f"larger than {limits.MAX_MANIFEST_BYTES} bytes; not read")
            return p.read_bytes()
        except OSError as e:
            raise _ImageProblem(f"cannot be read ({e.strerror or e})") from None


class _MemorySource:
    """Referenced files given to :func:`write_dataset`: arrays and bytes, and files on disk
    to copy or link (``sources``), by normalised path."""

    check_images = True

    def __init__(self, image_size_of: Mapping[str, tuple[int, int]], files: Mapping[str, bytes],
                 sources: Mapping[str, Path] | None = None) -> None:
        self.sizes = image_size_of
        self.files = files
        self.sources = sources or {}

    def contained(self, rel: str) -> bool:
        return True

    def image_size(self, rel: str, expected: tuple[int, int]) -> tuple[int, int]:
        if rel in self.sources:
            return _probe_image_bytes(_read_capped(self.sources[rel], expected), expected)
        if rel in self.files:
            return _probe_image_bytes(self.files[rel], expected)
        if rel not in self.sizes:
            raise _ImageProblem("no image for this path in `images`")
        return self.sizes[rel]

    def urdf_text(self, rel: str) -> bytes:
        if rel in self.sources:
            return Path(self.sources[rel]).read_bytes()
        if rel not in self.files:
            raise _ImageProblem("no such file (give it in `files`)")
        return self.files[rel]


class _ImageProblem(Exception):
    pass


#: PIL image modes of more than 16 bits a channel (refused: basecal reads 8- and 16-bit images).
_DEEP_MODES = ("F", "I", "I;32", "I;32B", "I;32L", "I;32S", "F;32", "F;32B", "F;64")


def _image_header(data: bytes) -> tuple[str, int, int]:
    """``(kind, width, height)`` of an encoded PNG/TIFF/JPEG from its header alone
    (no pixel is decoded); refuses images deeper than 16 bits a channel."""
    if len(data) == 0:
        raise _ImageProblem("empty file")
    kind = _sniff(data)
    if kind is None:
        raise _ImageProblem("not a PNG, TIFF or JPEG file")
    if kind == "png":
        if len(data) < 33 or data[12:16] != b"IHDR":
            raise _ImageProblem("truncated or corrupt PNG (no IHDR header)")
        w, h = struct.unpack(">II", data[16:24])
        if data[24] not in (1, 2, 4, 8, 16):
            raise _ImageProblem(f"PNG of bit depth {data[24]}; expected 8 or 16 bit")
        return kind, int(w), int(h)
    if _PILImage is None:  # pragma: no cover - PIL is a dependency of scikit-image
        img = _decode(data, kind)
        return kind, int(img.shape[1]), int(img.shape[0])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # PIL's DecompressionBombWarning: the caller checks the size
            with _PILImage.open(io.BytesIO(data)) as im:
                size, mode = im.size, im.mode
    except _PILImage.DecompressionBombError:
        raise _ImageProblem(f"the {kind.upper()} header declares an image beyond "
                            f"{2 * _PILImage.MAX_IMAGE_PIXELS} pixels; not decoded") from None
    except Exception as e:  # PIL raises SyntaxError, OSError, struct.error, ...
        raise _ImageProblem(f"unreadable or corrupt {kind.upper()} header ({e})") from None
    if mode in _DEEP_MODES:
        raise _ImageProblem(f"{kind.upper()} of mode {mode!r} (32-bit or floating point); expected 8 or 16 bit")
    return kind, int(size[0]), int(size[1])


def _probe_image_bytes(data: bytes, expected: tuple[int, int] | None = None) -> tuple[int, int]:
    """(width, height) of an encoded PNG/TIFF/JPEG, checking it is complete.

    The header is read first; an image whose header gives another size than
    ``expected`` is refused before anything is decoded. Then PNG: every
    chunk's CRC (catches truncation and corruption) without decoding; JPEG: the
    end-of-image marker; TIFF: decoded.
    """
    kind, w, h = _image_header(data)
    if expected is not None and (w, h) != tuple(expected):
        return w, h  # the caller refuses the size; nothing decoded
    if kind == "tiff" or _PILImage is None:
        _decode(data, kind)
        return w, h
    if kind == "jpeg":
        if not _jpeg_complete(data):
            raise _ImageProblem("truncated JPEG (no end-of-image marker)")
        return w, h
    _verify_png(data)
    return w, h


def _sniff(data: bytes) -> str | None:
    if data.startswith(_PNG_MAGIC):
        return "png"
    if data.startswith(_JPEG_MAGIC):
        return "jpeg"
    if data[:4] in _TIFF_MAGICS:
        return "tiff"
    return None


def _jpeg_complete(data: bytes) -> bool:
    return data.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9")


def _decode(data: bytes, kind: str | None = None) -> np.ndarray:
    if len(data) == 0:
        raise _ImageProblem("empty file")
    kind = kind or _sniff(data)
    if kind is None:
        raise _ImageProblem("not a PNG, TIFF or JPEG file")
    if kind == "jpeg" and not _jpeg_complete(data):
        raise _ImageProblem("truncated JPEG (no end-of-image marker)")
    if kind == "png":
        img = decode_png(data)  # a plain PNG, its CRCs checked: decoded here, ~2.5x OpenCV's speed
        if img is not None:
            return img
        _verify_png(data)  # CRCs first: libpng would print its complaints on the terminal
    with _c_stderr_captured() as said:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    why = f" ({said[0]})" if said and said[0] else ""
    if img is None or img.size == 0:
        raise _ImageProblem(f"unreadable, corrupt or truncated {kind.upper()} image{why}")
    if why:  # decoded, but the codec reported damage: refused rather than used half-decoded
        raise _ImageProblem(f"corrupt {kind.upper()} image{why}")
    return img


def _verify_png(data: bytes) -> None:
    """Every chunk's CRC of a PNG (no decoding), by PIL."""
    if _PILImage is None:  # pragma: no cover
        return
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with _PILImage.open(io.BytesIO(data)) as im:
                im.verify()
    except Exception as e:  # PIL raises SyntaxError, OSError, struct.error, ...
        raise _ImageProblem(f"unreadable or corrupt image ({e})") from None


@contextlib.contextmanager
def _c_stderr_captured():
    """Capture what C libraries (libpng, libjpeg, libtiff) write on file descriptor 2;
    yields a list that holds the first line afterwards."""
    said: list[str] = []
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all
        yield said
        return
    import tempfile

    with tempfile.TemporaryFile() as tmp:
        try:
            sys.stderr.flush()
        except (AttributeError, ValueError, OSError):
            pass
        os.dup2(tmp.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read(4096).decode("utf-8", "replace").strip()
            if text:
                said.append(text.splitlines()[0].strip())
