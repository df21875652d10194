"""Stage 2 of ``basecal run``: the target in every frame's image.

:func:`extract_targets` runs :func:`pipeline.vision.blobs.extract_blob` on
every frame of a dataset that has an image and returns a :class:`Blobs`
record: one :class:`FrameTarget` a frame, with the blob or the reason it was
refused. A refused image costs the camera that frame only; the frame's joints
still serve the encoders.

The records are kept by column (:class:`FrameTargets`: one row a frame, every
number of its :class:`~pipeline.vision.blobs.Blob` in one float array), since
a long folder's thousands of small Python objects took five times the memory
of their numbers; a :class:`FrameTarget` is rebuilt, equal field by field,
when one is asked for.

A folder of :data:`PARALLEL_MIN_IMAGES` images or more is spread over one
forked worker a core: each worker decodes its frames' files and measures them,
so decoding runs in parallel too, and the images stream through the workers
(one at a time each; none is held), only the small per-frame records coming
back, in frame order, each packed into the columns as it arrives.
"""

from __future__ import annotations

import dataclasses
import operator
import os
import typing
from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Mapping

import numpy as np

from pipeline.io.dataset import Dataset, DatasetError, Frame, read_image
from pipeline.vision.blobs import Blob, BlobEllipse, BlobParams, BlobQuality, BlobRejected, build_tables, extract_blob

__all__ = ["FrameTarget", "FrameTargets", "Blobs", "extract_targets", "PARALLEL_MIN_IMAGES", "DEFAULT_BLOB_PARAMS"]

#: Images from which extraction is spread over worker processes.
PARALLEL_MIN_IMAGES = 24

#: Extraction settings of ``basecal run``: images as stored (OpenCV's BGR order).
DEFAULT_BLOB_PARAMS = BlobParams(channel_order="bgr")


@dataclass(frozen=True, eq=False, slots=True)
class FrameTarget:
    """The target in one frame's image, or why there is none.

    Attributes
    ----------
    frame : int
        Index in the manifest's ``frames[]``.
    session : str
        ``"planned"`` or ``"actual"``.
    point : int
        Grid point.
    image : str
        The image path as the manifest gives it.
    blob : Blob or None
        The measured target; None when refused.
    reason : str or None
        Why it was refused: one of :data:`pipeline.vision.blobs.REJECT_REASONS`,
        or ``"image"`` when the file itself is unusable (missing, corrupt,
        wrong size).
    message : str or None
        The refusal in full, naming the file, the frame and the field.
    """

    frame: int
    session: str
    point: int
    image: str
    blob: Blob | None = None
    reason: str | None = None
    message: str | None = None

    @property
    def ok(self) -> bool:
        """A target was measured."""
        return self.blob is not None


# --------------------------------------------------------------------------
# the records by column
# --------------------------------------------------------------------------

#: Column kind of each annotated field type of the blob records (a nested record is flattened).
_KIND_OF_TYPE = {np.ndarray: "uv", float: "float", bool: "bool", int: "int", str: "str"}
#: Float columns a kind takes (``"str"`` is a code column instead).
_WIDTH = {"uv": 2, "float": 1, "bool": 1, "int": 1}
#: Largest integer a float64 column holds exactly.
_INT_EXACT = 2 ** 53


def _blob_layout(cls: type = Blob, prefix: str = "") -> tuple:
    """``(path, kind)`` of every leaf field of ``cls`` (nested records flattened), in field order.

    ``kind`` is None for a field no column can hold (a type other than those of
    :data:`_KIND_OF_TYPE`, or a field not set by ``__init__``): packing a blob then raises.
    """
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if dataclasses.is_dataclass(t) and f.init:
            out += _blob_layout(t, f"{prefix}{f.name}.")
        else:
            out.append((prefix + f.name, _KIND_OF_TYPE.get(t) if f.init else None))
    return tuple(out)


#: Every leaf field of :class:`Blob`, by dotted path (``"quality.contrast"``), with its column kind.
BLOB_LAYOUT = _blob_layout()
_UNSUPPORTED = tuple(p for p, k in BLOB_LAYOUT if k is None)
_NUMERIC = tuple((p, k) for p, k in BLOB_LAYOUT if k in _WIDTH)
_STRINGS = tuple(p for p, k in BLOB_LAYOUT if k == "str")
#: ``{path: float column (int) or columns (slice)}`` of the numeric fields.
_COLUMN: dict = {}
N_FLOAT_COLUMNS = 0
for _p, _k in _NUMERIC:
    _COLUMN[_p] = slice(N_FLOAT_COLUMNS, N_FLOAT_COLUMNS + 2) if _k == "uv" else N_FLOAT_COLUMNS
    N_FLOAT_COLUMNS += _WIDTH[_k]
del _p, _k
_KIND = dict(BLOB_LAYOUT)
_CODE_COLUMN = {p: j for j, p in enumerate(_STRINGS)}
_GET_LEAVES = operator.attrgetter(*(p for p, _ in BLOB_LAYOUT))
_NAN_ROW = [float("nan")] * N_FLOAT_COLUMNS
_NO_CODES = [-1] * len(_STRINGS)
#: The array fields, and their float columns in that order.
_UV_PATHS = tuple(p for p, k in BLOB_LAYOUT if k == "uv")
_UV_COLUMNS = np.array([c for p in _UV_PATHS for c in range(_COLUMN[p].start, _COLUMN[p].stop)], dtype=np.intp)


def _builder(cls: type, prefix: str = "") -> tuple:
    """``(cls, ((field, kind, where), ...))``: how a record is rebuilt from its row.

    ``where``: the float column of a number, bool or int; the array field's
    place in :data:`_UV_PATHS`; the code column of a string; the nested record's builder.
    """
    items = []
    for f in dataclasses.fields(cls):
        path = prefix + f.name
        if path in _UV_PATHS:
            items.append((f.name, "uv", _UV_PATHS.index(path)))
        elif path in _COLUMN:
            items.append((f.name, _KIND[path], _COLUMN[path]))
        elif path in _CODE_COLUMN:
            items.append((f.name, "str", _CODE_COLUMN[path]))
        elif path in _UNSUPPORTED:
            continue
        else:
            items.append((f.name, "record", _builder(typing.get_type_hints(cls)[f.name], path + ".")))
    return cls, tuple(items)


_BLOB_BUILDER = _builder(Blob)


def _rebuild(builder: tuple, vals: list, uv: np.ndarray, codes: list, tables: tuple):
    """The record of one row: ``vals`` its floats, ``uv`` its (len(_UV_PATHS), 2) array fields, ``codes``
    its string codes into ``tables``."""
    cls, items = builder
    kw = {}
    for name, kind, where in items:
        if kind == "float":
            kw[name] = vals[where]
        elif kind == "uv":
            kw[name] = uv[where]
        elif kind == "bool":
            kw[name] = vals[where] != 0.0
        elif kind == "int":
            kw[name] = int(vals[where])
        elif kind == "str":
            kw[name] = tables[where][codes[where]]
        else:
            kw[name] = _rebuild(where, vals, uv, codes, tables)
    return cls(**kw)


def _code(table: dict, value) -> int:
    c = table.get(value)
    if c is None:
        c = table[value] = len(table)
    return c


def _int(value, what: str) -> int:
    if type(value) is int or isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return int(value)
    raise TypeError(f"FrameTargets: {what} must be an int, not {type(value).__name__} {value!r}")


def _finish(buf: array, dtype, shape: tuple = (-1,)) -> np.ndarray:
    """A read-only array of its own of a packed buffer's values."""
    if len(buf):
        out = np.frombuffer(buf, dtype=dtype).reshape(shape).copy()
    else:
        out = np.zeros(tuple(max(s, 0) for s in shape), dtype)
    out.setflags(write=False)
    return out


def _small_codes(codes: np.ndarray, n_values: int) -> np.ndarray:
    out = codes.astype(np.int8 if n_values < 127 else np.int32)
    out.setflags(write=False)
    return out


class FrameTargets(Sequence):
    """The extraction's per-frame records, stored by column: a sequence of :class:`FrameTarget`.

    Parameters
    ----------
    targets : iterable of FrameTarget
        Packed one by one as they arrive (a worker stream is not gathered
        first); each blob's fields are checked: a value no column can hold
        exactly (not a number, bool or int where the record says so, an array
        not of shape (2,)) raises ``TypeError``.

    Notes
    -----
    One row a frame: ``frame``, ``point`` (int64), ``ok`` (bool), the session
    and each string field of the blob as a code into a tuple of the distinct
    values, the image paths in a list, and every number of the blob in one
    ``(n, N_FLOAT_COLUMNS)`` float64 array (the layout follows the fields of
    :class:`Blob`, :class:`BlobEllipse` and :class:`BlobQuality`, see
    :data:`BLOB_LAYOUT`; bools and ints are stored exactly and given back as
    such; the row of a frame without a blob is NaN). The ``reason`` and
    ``message`` of a refused frame are kept by row. Indexing with an int gives
    a new :class:`FrameTarget` equal field by field to the one packed (its
    arrays float64, read-only); a slice gives a tuple of them.
    """

    def __init__(self, targets: Iterable[FrameTarget] = ()):
        frame, point, session, ok = array("q"), array("q"), array("i"), array("b")
        num, codes = array("d"), array("i")
        images, notes = [], {}
        sessions: dict = {}
        strings = [dict() for _ in _STRINGS]
        for i, t in enumerate(targets):
            if type(t) is not FrameTarget:
                raise TypeError(f"FrameTargets: item {i} is a {type(t).__name__}, not a FrameTarget")
            frame.append(_int(t.frame, f"item {i}: frame"))
            point.append(_int(t.point, f"item {i}: point"))
            if not isinstance(t.session, str):
                raise TypeError(f"FrameTargets: item {i}: session must be a str, not {t.session!r}")
            session.append(_code(sessions, t.session))
            images.append(t.image)
            if t.reason is not None or t.message is not None:
                notes[i] = (t.reason, t.message)
            if t.blob is None:
                ok.append(0)
                num.extend(_NAN_ROW)
                codes.extend(_NO_CODES)
            else:
                ok.append(1)
                _pack_blob(t.blob, num, codes, strings, i)
        n = len(frame)
        self._frame = _finish(frame, np.int64)
        self._point = _finish(point, np.int64)
        self._ok = _finish(ok, np.int8).astype(bool)
        self._ok.setflags(write=False)
        self._session = _small_codes(_finish(session, np.int32), len(sessions))
        self._session_names = tuple(sessions)
        self._values = _finish(num, np.float64, (n, N_FLOAT_COLUMNS))
        self._codes = _small_codes(_finish(codes, np.int32, (n, len(_STRINGS))), max(map(len, strings), default=0))
        self._strings = tuple(tuple(s) for s in strings)
        self._images = images
        self._notes = notes

    # ---------------------------------------------------------------- sequence

    def __len__(self) -> int:
        return len(self._frame)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return tuple(self._target(i) for i in range(*index.indices(len(self))))
        try:
            i = operator.index(index)
        except TypeError:
            raise TypeError(f"FrameTargets indices must be integers or slices, not {type(index).__name__}") from None
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"FrameTargets index {index} out of range ({n} frames)")
        return self._target(i + n if i < 0 else i)

    def __iter__(self) -> Iterator[FrameTarget]:
        for i in range(len(self)):
            yield self._target(i)

    def __repr__(self) -> str:
        return f"FrameTargets({len(self)} frames, {int(self._ok.sum())} accepted)"

    def __setstate__(self, state: dict) -> None:
        """Unpickled: the columns read-only again (the column properties hand them out as they are)."""
        self.__dict__.update(state)
        for v in self.__dict__.values():
            if isinstance(v, np.ndarray):
                v.setflags(write=False)

    def _blob(self, i: int) -> Blob:
        row = self._values[i]
        uv = row[_UV_COLUMNS].reshape(-1, 2)  # a copy of its own, the blob's arrays views of it
        uv.setflags(write=False)
        return _rebuild(_BLOB_BUILDER, row.tolist(), uv, self._codes[i].tolist(), self._strings)

    def _target(self, i: int) -> FrameTarget:
        reason, message = self._notes.get(i, (None, None))
        return FrameTarget(frame=int(self._frame[i]), session=self._session_names[self._session[i]],
                           point=int(self._point[i]), image=self._images[i],
                           blob=self._blob(i) if self._ok[i] else None, reason=reason, message=message)

    def _rows(self, mask: np.ndarray) -> tuple[FrameTarget, ...]:
        """The records of the rows where ``mask`` (n,) bool holds, in order."""
        return tuple(self._target(i) for i in np.flatnonzero(mask).tolist())

    def _by_frame(self) -> dict[int, Blob]:
        """``{frame index: Blob}`` of the rows with a blob (the last row of a repeated frame)."""
        rows = np.flatnonzero(self._ok).tolist()
        return {f: self._blob(i) for f, i in zip(self._frame[rows].tolist(), rows)}

    # ---------------------------------------------------------------- columns

    @property
    def frame(self) -> np.ndarray:
        """(n,) int64: every row's frame index (read-only)."""
        return self._frame

    @property
    def point(self) -> np.ndarray:
        """(n,) int64: every row's grid point (read-only)."""
        return self._point

    @property
    def ok(self) -> np.ndarray:
        """(n,) bool: the rows with a blob (read-only)."""
        return self._ok

    @property
    def frames_ok(self) -> np.ndarray:
        """(N,) int64: frame indices of the N rows with a blob."""
        return self._frame[self._ok]

    @property
    def centroid_uv(self) -> np.ndarray:
        """(N, 2) float64, px: centroids of the rows with a blob, as measured (distorted)."""
        return self.column("centroid_uv")

    @property
    def area_px2(self) -> np.ndarray:
        """(N,) float64, px²: silhouette areas of the rows with a blob."""
        return self.column("area_px2")

    def column(self, path: str) -> np.ndarray | tuple:
        """One field of the blobs of the N rows with a blob, by its dotted path in :data:`BLOB_LAYOUT`.

        Parameters
        ----------
        path : str
            For example ``"centroid_uv"``, ``"ellipse.semi_axes"`` or ``"quality.noise_std"``.

        Returns
        -------
        ndarray or tuple of str
            (N, 2) float64 for an array field, (N,) float64, bool or int64 for
            a number, bool or int; a tuple of N str for a string field.
        """
        if path in _CODE_COLUMN:
            names = self._strings[_CODE_COLUMN[path]]
            return tuple(names[c] for c in self._codes[self._ok, _CODE_COLUMN[path]].tolist())
        if path not in _COLUMN:
            raise KeyError(f"no blob field {path!r}; the fields: {', '.join(p for p, _ in BLOB_LAYOUT)}")
        out = self._values[self._ok, _COLUMN[path]]
        kind = _KIND[path]
        return out.astype(bool) if kind == "bool" else out.astype(np.int64) if kind == "int" else out


def _pack_blob(blob, num: array, codes: array, strings: list, i: int) -> None:
    """Append one blob's numbers to ``num`` and its string codes to ``codes``, each value checked."""
    if type(blob) is not Blob or type(blob.ellipse) is not BlobEllipse or type(blob.quality) is not BlobQuality:
        raise TypeError(f"FrameTargets: item {i}: blob must be a Blob of a BlobEllipse and a BlobQuality, "
                        f"not {type(blob).__name__}")
    if _UNSUPPORTED:
        raise TypeError(f"FrameTargets: no column holds the blob field(s) {', '.join(_UNSUPPORTED)}")
    row = []
    s = 0
    for v, (path, kind) in zip(_GET_LEAVES(blob), BLOB_LAYOUT):
        if kind == "float":
            if type(v) is not float:
                if isinstance(v, (bool, np.bool_)) or not isinstance(v, (float, int, np.floating, np.integer)):
                    raise TypeError(f"FrameTargets: item {i}: blob.{path} must be a number, not {v!r}")
                v = float(v)
            row.append(v)
        elif kind == "uv":
            if not (isinstance(v, np.ndarray) and v.shape == (2,) and v.dtype.kind in "fiu"):
                raise TypeError(f"FrameTargets: item {i}: blob.{path} must be a real array of shape (2,), "
                                f"not {v!r}")
            row += v.tolist()
        elif kind == "bool":
            if not isinstance(v, (bool, np.bool_)):
                raise TypeError(f"FrameTargets: item {i}: blob.{path} must be a bool, not {v!r}")
            row.append(1.0 if v else 0.0)
        elif kind == "int":
            v = _int(v, f"item {i}: blob.{path}")
            if not -_INT_EXACT <= v <= _INT_EXACT:
                raise TypeError(f"FrameTargets: item {i}: blob.{path} = {v} is too large to store exactly")
            row.append(float(v))
        else:  # "str"
            if not isinstance(v, str):
                raise TypeError(f"FrameTargets: item {i}: blob.{path} must be a str, not {v!r}")
            codes.append(_code(strings[s], v))
            s += 1
    num.extend(row)


@dataclass(frozen=True, eq=False)
class Blobs:
    """The record of the extraction stage: one entry a frame with an image, in manifest order.

    Parameters
    ----------
    targets : iterable of FrameTarget
        Packed by column into a :class:`FrameTargets` (kept as is when it is one).
    params : BlobParams
        The extraction settings used.

    Attributes
    ----------
    targets : FrameTargets
        The frames' records by column; a sequence of :class:`FrameTarget`
        (an int index gives one, a slice a tuple of them).
    params : BlobParams
    """

    targets: FrameTargets
    params: BlobParams = DEFAULT_BLOB_PARAMS

    def __post_init__(self) -> None:
        if not isinstance(self.targets, FrameTargets):
            object.__setattr__(self, "targets", FrameTargets(self.targets))

    @property
    def accepted(self) -> tuple[FrameTarget, ...]:
        """The frames whose image gave a target, in manifest order (records built on each call)."""
        return self.targets._rows(self.targets.ok)

    @property
    def rejected(self) -> tuple[FrameTarget, ...]:
        """The frames whose image was refused, in manifest order (records built on each call)."""
        return self.targets._rows(~self.targets.ok)

    def by_frame(self) -> dict[int, Blob]:
        """``{frame index: Blob}`` of the accepted frames (blobs built on each call)."""
        return self.targets._by_frame()

    @property
    def frames(self) -> np.ndarray:
        """(N,) int: frame indices of the N accepted targets."""
        return self.targets.frames_ok.astype(int, copy=False)

    @property
    def centroid_uv(self) -> np.ndarray:
        """(N, 2) float, px: centroids of the N accepted targets, as measured (distorted)."""
        return self.targets.centroid_uv

    @property
    def area_px2(self) -> np.ndarray:
        """(N,) float, px²: silhouette areas of the N accepted targets."""
        return self.targets.area_px2


def _label(f: Frame, **kw) -> FrameTarget:
    return FrameTarget(frame=int(f.index), session=f.session, point=int(f.point), image=f.image, **kw)


def _measure(ds: Dataset, f: Frame, params: BlobParams, images: Mapping | None) -> FrameTarget:
    try:
        img = images[f.image] if images is not None else read_image(ds, f)
        return _label(f, blob=extract_blob(img, params=params))
    except BlobRejected as exc:
        return _label(f, reason=exc.reason,
                      message=f"{f.image}: frames[{f.index}]: image rejected ({exc.reason}): {exc.message}")
    except DatasetError as exc:
        return _label(f, reason="image", message=str(exc))


_WORK: tuple | None = None  # (dataset, frames, params) inherited by forked workers


def _measure_one(i: int) -> FrameTarget:
    ds, frames, params = _WORK
    return _measure(ds, frames[i], params, None)


def _chunk(n_frames: int, n_workers: int) -> int:
    """Frames a worker takes at a time: enough to keep the messages few, small enough
    that the workers finish together (and that a long folder streams)."""
    return max(1, min(16, n_frames // (8 * n_workers)))


def _n_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def extract_targets(
    ds: Dataset,
    *,
    params: BlobParams = DEFAULT_BLOB_PARAMS,
    images: Mapping[str, np.ndarray] | None = None,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Blobs:
    """The target in every image of a dataset.

    Parameters
    ----------
    ds : Dataset
        Loaded (images need not have been checked: a bad file refuses its frame only).
    params : BlobParams
        Extraction settings (default: OpenCV channel order, as files are read).
    images : mapping of str to (H, W) or (H, W, C) ndarray, optional
        In-memory images by the manifest's image path (for example a generated
        dataset not yet written); default: read each file.
    workers : int, optional
        Worker processes; default all cores for :data:`PARALLEL_MIN_IMAGES`
        images or more (forked, so they inherit the loaded dataset), else 1.
        Each worker reads and measures its frames, a few at a time; results
        come back in frame order whatever the scheduling.
    progress : callable, optional
        Called as ``progress(done, total)`` in this process as each frame's
        result arrives (``done`` frames of ``total`` measured; a progress bar's update).

    Returns
    -------
    Blobs
        One :class:`FrameTarget` a frame that has an image, in manifest order,
        packed by column (:class:`FrameTargets`) as each result arrives.
    """
    global _WORK
    import multiprocessing as mp

    frames = [f for f in ds.frames if f.image is not None]
    n = _n_workers() if workers is None else int(workers)
    if images is not None or len(frames) < PARALLEL_MIN_IMAGES and workers is None or n <= 1 \
            or "fork" not in mp.get_all_start_methods():
        return Blobs(FrameTargets(_reported((_measure(ds, f, params, images) for f in frames), len(frames), progress)),
                     params)
    n = min(n, 8, len(frames))
    _before_fork(frames)
    _WORK = (ds, frames, params)
    try:
        with mp.get_context("fork").Pool(n) as pool:
            out = FrameTargets(_reported(pool.imap(_measure_one, range(len(frames)), chunksize=_chunk(len(frames), n)),
                                         len(frames), progress))
    finally:
        _WORK = None
    return Blobs(out, params)


def _before_fork(frames: Iterable[Frame] = ()) -> None:
    """What every worker would otherwise build or import at its first frame (~25 ms of CPU each), done
    once here so that the forked workers share it: the edge fit's tables and compiled kernel, and the
    modules imported on first use (numpy.ma, by np.median's NaN check; skimage's contour tracer;
    tempfile, by the decoder's capture of libpng's messages; the PNG fast path's unfilter and
    libdeflate; PIL's format plugins, by the first header of another format it reads or the first
    PNG it checks: its common ones (10 ms) where ``frames`` name a JPEG, or PNGs are all decoded by
    OpenCV, and all of them (TIFF's among them) where they name another format)."""
    import tempfile  # noqa: F401

    import numpy.ma  # noqa: F401
    from skimage.measure import find_contours  # noqa: F401

    from pipeline.io.png import fast_path_available, prepare_decoder
    from pipeline.vision.limb import _kernel

    prepare_decoder()
    kinds = {os.path.splitext(f.image)[1].lower() for f in frames if f.image}
    if kinds - {".png"} or not fast_path_available():
        from PIL import Image

        Image.preinit()
        if kinds - {".png", ".jpg", ".jpeg"}:
            Image.init()
    build_tables()
    _kernel()


def _reported(results: Iterable[FrameTarget], total: int, progress) -> Iterable[FrameTarget]:
    """The results as they come, ``progress(done, total)`` called as each arrives (once it is packed)."""
    if progress is None:
        return results
    return _counted(results, total, progress)


def _counted(results: Iterable[FrameTarget], total: int, progress) -> Iterator[FrameTarget]:
    for done, t in enumerate(results, 1):
        yield t
        progress(done, total)
