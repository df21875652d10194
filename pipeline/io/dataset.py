"""Load, validate and write recorded-dataset folders (format version 1).

The format is specified in ``docs/dataset-format.md``; that page is the
contract with every other tool. A dataset is one folder::

    my-dataset/
      dataset.json          the manifest (required)
      planned/000.png ...   images taken at the planned base
      actual/000.png  ...   images taken at the actual base
      truth.json            synthetic data only; never read by the loader

:func:`load_dataset` turns a folder into a frozen :class:`Dataset` or refuses
it with a :class:`DatasetError` whose message names the file, the frame and
the field, e.g.::

    dataset.json: frames[3] (actual, point 2): field 'joints': expected 6 numbers, got 5

Problems confined to one frame (NaN joints, a missing, unreadable or
wrongly sized image) raise a :class:`BadFrameError` (a :class:`DatasetError`);
with ``on_bad_frame='drop'`` such frames are left out instead and listed in
:attr:`Dataset.rejected_frames`. Structural problems (schema violations) are
always refused.

Writing lives in :mod:`pipeline.io.writer` (:func:`~pipeline.io.writer.write_dataset`,
the same validation, atomic and byte-for-byte deterministic); the image files'
reading, header probes and decoding in :mod:`pipeline.io.images`.

Nothing here modifies an input folder.
"""

from __future__ import annotations

import contextlib
import contextvars
import difflib
import json
import os
import posixpath
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field as dc_field, fields as dc_fields
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Mapping

import numpy as np

from cameras.refraction import CameraPort, FlatPort, unproject_port
from cameras.transforms import check_rigid, nearest_rotation
from pipeline.io import limits
from pipeline.io.images import _decode, _DiskSource, _image_header, _ImageProblem, _MemorySource, _read_capped


__all__ = [
    "FORMAT",
    "VERSION",
    "SESSIONS",
    "MANIFEST_NAME",
    "TRUTH_NAME",
    "DIST_COUNTS",
    "IMAGE_EXTENSIONS",
    "DatasetError",
    "BadFrameError",
    "DatasetWarning",
    "EXTENSION_PREFIX",
    "MANIFEST_KEYS",
    "frame_cap",
    "CameraSpec",
    "AreaLaw",
    "TargetSpec",
    "RobotSpec",
    "Frame",
    "Dataset",
    "load_dataset",
    "validate_manifest",
    "read_image",
    "load_truth",
]

#: The ``format`` value of every manifest.
FORMAT = "basecal-dataset"
#: The only ``version`` this module reads and writes.
VERSION = 1
#: Valid ``frames[].session`` values.
SESSIONS = ("planned", "actual")
#: File name of the manifest inside a dataset folder.
MANIFEST_NAME = "dataset.json"
#: File name of the synthetic ground truth inside a dataset folder.
TRUTH_NAME = "truth.json"
#: Allowed numbers of OpenCV distortion coefficients.
DIST_COUNTS = (4, 5, 8, 12, 14)
#: Image file extensions that may be written (any case).
IMAGE_EXTENSIONS = (".png", ".tif", ".tiff", ".jpg", ".jpeg")

#: Keys a user may add anywhere for their own notes start with this; basecal
#: keeps them and reads nothing from them. Any other unknown key is refused.
EXTENSION_PREFIX = "x-"

#: The keys of each object of the manifest (format version 1); ``[]`` marks
#: the elements of a list. Version 1 only grows by optional keys, each
#: documented in ``docs/dataset-format.md`` with its frame and units.
MANIFEST_KEYS: dict[str, tuple[str, ...]] = {
    "": ("format", "version", "name", "camera", "target", "robot", "grid", "noise", "frames"),
    "camera": ("image_size", "K", "dist", "T_base_camera", "port"),
    "camera.port": ("distance_mm", "glass_mm", "n_glass", "n_water", "n_air", "normal"),
    "target": ("shape", "radius", "area_law"),
    "target.area_law": ("A0", "z0"),
    "robot": ("name", "T_base_link0", "dh", "urdf", "tip", "T_flange_tool", "joint_limits"),
    "robot.dh[]": ("a", "alpha", "d", "offset", "name"),
    "noise": ("pixel_std", "joint_std"),
    "frames[]": ("session", "point", "image", "joints"),
}

_FRAME_CAP: contextvars.ContextVar[int] = contextvars.ContextVar("basecal_frame_cap", default=limits.MAX_FRAMES)


@contextlib.contextmanager
def frame_cap(n: int):
    """Raise (or lower) the largest number of frames a dataset may hold, within a ``with`` block.

    Every :func:`load_dataset` in the block that is not given ``max_frames``
    uses ``n`` instead of :data:`pipeline.io.limits.MAX_FRAMES` (what
    ``--max-frames`` of the commands sets).

    Parameters
    ----------
    n : int
        At least 1.
    """
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"the frame cap must be an integer >= 1, got {n!r}")
    token = _FRAME_CAP.set(n)
    try:
        yield
    finally:
        _FRAME_CAP.reset(token)




# --------------------------------------------------------------------------- errors


class DatasetError(ValueError):
    """A dataset (or a manifest to be written) breaks the format.

    Parameters
    ----------
    file : str
        The offending file, relative to the dataset folder (``"dataset.json"``,
        ``"planned/000.png"``), or the folder itself when it is missing.
    reason : str
        What is wrong.
    frame : int or None
        Index in ``frames[]`` of the offending frame, or None.
    field : str or None
        Dotted path of the offending field, e.g. ``"camera.K"`` or
        ``"frames[3].joints"``.
    context : str or None
        Description of the frame shown after its index, e.g. ``"actual, point 2"``.
    line, column : int or None
        Position in the file (invalid JSON only).

    Attributes
    ----------
    file, frame, field, reason, context, line, column
        As the parameters.

    Notes
    -----
    ``str(err)`` reads
    ``dataset.json: frames[3] (actual, point 2): field 'joints': expected 6 numbers, got 5``.
    """

    def __init__(
        self,
        file: str,
        reason: str,
        *,
        frame: int | None = None,
        field: str | None = None,
        context: str | None = None,
        line: int | None = None,
        column: int | None = None,
    ) -> None:
        self.file = str(file)
        self.reason = reason
        self.frame = frame
        self.field = field
        self.context = context
        self.line = line
        self.column = column
        super().__init__(self._format())

    def _format(self) -> str:
        parts = [self.file]
        if self.line is not None:
            parts.append(f"line {self.line}, column {self.column}")
        shown = self.field
        if self.frame is not None:
            prefix = f"frames[{self.frame}]"
            parts.append(f"{prefix} ({self.context})" if self.context else prefix)
            if shown is not None and shown.startswith(prefix):
                shown = shown[len(prefix):].lstrip(".") or None
        if shown:
            parts.append(f"field '{shown}'")
        parts.append(self.reason)
        return ": ".join(parts)

    def __reduce__(self):  # keep the keyword attributes through pickling
        kw = dict(frame=self.frame, field=self.field, context=self.context, line=self.line, column=self.column)
        return (_rebuild_error, (type(self), self.file, self.reason, kw))


class BadFrameError(DatasetError):
    """A problem confined to one frame: ``on_bad_frame='drop'`` leaves the frame out.

    Raised for non-finite numbers in a frame (NaN joints) and for a referenced
    image that is missing, unreadable (corrupt, empty, truncated) or of the
    wrong size.
    """


#: A transform whose rotation is orthonormal to this but not to
#: ``cameras.transforms.RIGIDITY_TOL`` (a matrix written with 3 or 4 decimals)
#: is re-orthonormalised with a warning rather than refused.
ROUNDED_RIGIDITY_TOL = 2e-3


class DatasetWarning(UserWarning):
    """Something in a dataset that loads but deserves attention (unpaired points, dropped frames)."""


def _rebuild_error(cls, file, reason, kw):
    return cls(file, reason, **kw)


# --------------------------------------------------------------------------- data classes


def _frozen_array(a: Any) -> np.ndarray:
    arr = np.array(a, dtype=float)
    arr.flags.writeable = False
    return arr


def _values_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return False
        return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_values_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_values_equal(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True  # NaN == NaN for the purpose of comparing datasets
    return bool(a == b)


class _ArrayEq:
    """``==`` field by field, arrays compared with ``np.array_equal``."""

    __slots__ = ()  # subclasses with slots keep no __dict__
    __hash__ = None  # type: ignore[assignment]

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_values_equal(getattr(self, f.name), getattr(other, f.name)) for f in dc_fields(self))


@dataclass(frozen=True, eq=False)
class CameraSpec(_ArrayEq):
    """The camera of a dataset.

    Attributes
    ----------
    image_size : tuple of int
        ``(width, height)``, px.
    K : (3, 3) float64
        OpenCV camera matrix, px.
    dist : (k,) float64
        OpenCV distortion coefficients (k in 4, 5, 8, 12, 14); ``zeros(5)`` when absent.
    T_base_camera : (4, 4) float64
        Pose of the camera (optical frame) in the base frame, mm.
    port : cameras.refraction.CameraPort or None
        A flat refractive port in front of the lens (``camera.port``); then
        ``K``, ``dist`` and ``T_base_camera`` are the air camera's, behind the
        port. None: air.
    """

    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    T_base_camera: np.ndarray
    port: CameraPort | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        for name in ("K", "dist", "T_base_camera"):
            object.__setattr__(self, name, _frozen_array(getattr(self, name)))


@dataclass(frozen=True, eq=False)
class AreaLaw(_ArrayEq):
    """Depth from blob area: ``z = z0 * sqrt(A0 / A)``.

    Attributes
    ----------
    A0 : float
        Area in px² at depth ``z0``.
    z0 : float
        Camera depth in mm at which ``A0`` was measured.
    """

    A0: float
    z0: float


@dataclass(frozen=True, eq=False)
class TargetSpec(_ArrayEq):
    """The target on the end-effector.

    Attributes
    ----------
    shape : str
        ``"sphere"`` or ``"disc"`` (a disc faces the camera).
    radius : float
        mm.
    area_law : AreaLaw or None
        None: to be derived from the radius and K.
    """

    shape: str
    radius: float
    area_law: AreaLaw | None = None


@dataclass(frozen=True, eq=False)
class RobotSpec(_ArrayEq):
    """The manipulator.

    Attributes
    ----------
    name : str or None
        A label.
    dh : list of dict or None
        Standard DH rows ``{"a", "alpha", "d", "offset"}`` (floats; any extra
        keys of the manifest kept), one a joint:
        ``T = Rz(q + offset) Tz(d) Tx(a) Rx(alpha)``.
    urdf : str or None
        URDF file, relative to the dataset folder.
    tip : str or None
        URDF link at the target centre (required with ``urdf``).
    T_base_link0 : (4, 4) float64
        Pose of the first DH frame in the base frame (default identity).
    T_flange_tool : (4, 4) float64
        Pose of the target centre in the last DH frame (default identity).
    raw : dict
        The manifest's ``robot`` object as parsed.
    """

    name: str | None
    dh: list[dict] | None
    urdf: str | None
    tip: str | None
    T_base_link0: np.ndarray
    T_flange_tool: np.ndarray
    raw: dict = dc_field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("T_base_link0", "T_flange_tool"):
            object.__setattr__(self, name, _frozen_array(getattr(self, name)))

    @property
    def dh_table(self) -> np.ndarray | None:
        """``(n, 4)`` float64 array of the DH rows, columns ``[a, alpha, d, offset]``; None without DH."""
        if self.dh is None:
            return None
        return np.array([[r["a"], r["alpha"], r["d"], r.get("offset", 0.0)] for r in self.dh], dtype=float)


@dataclass(frozen=True, eq=False, slots=True)
class Frame(_ArrayEq):
    """One entry of ``frames[]``: a (session, grid point) record.

    Attributes
    ----------
    index : int
        Position in the manifest's ``frames[]`` (kept when other frames are dropped).
    session : str
        ``"planned"`` or ``"actual"``.
    point : int
        Grid-point index; pairs a planned frame with an actual one.
    image : str or None
        Image path relative to the dataset folder, as written in the manifest.
    joints : (n,) float64 or None
        Encoder readings, rad.
    """

    index: int
    session: str
    point: int
    image: str | None = None
    joints: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.joints is not None:
            object.__setattr__(self, "joints", _frozen_array(self.joints))


@dataclass(frozen=True, eq=False)
class Dataset(_ArrayEq):
    """A loaded, validated dataset folder.

    Attributes
    ----------
    root : Path
        The dataset folder (absolute).
    name : str
        The manifest's ``name``, or the folder name.
    camera : CameraSpec
    target : TargetSpec
    robot : RobotSpec
    grid : (M, 3) float64 or None
        Nominal grid points in the planned frame, mm.
    noise : dict
        ``{"pixel_std": float or None, "joint_std": float or (n,) float64 or None}``
        plus any extra keys of the manifest's ``noise``.
    frames : tuple of Frame
        The accepted frames in manifest order.
    warnings : tuple of str
        Non-fatal findings (unpaired points, dropped frames).
    manifest : dict
        The raw parsed ``dataset.json``.
    rejected_frames : tuple of (int, str)
        ``(index, reason)`` of the frames dropped by ``on_bad_frame='drop'``.
    rejected_joints : tuple of (int, str)
        ``(index, reason)`` of the frames kept by ``on_bad_frame='drop'``
        without their joints (non-finite joints, a usable image): the frame
        still serves the camera.
    """

    root: Path
    name: str
    camera: CameraSpec
    target: TargetSpec
    robot: RobotSpec
    grid: np.ndarray | None
    noise: dict
    frames: tuple[Frame, ...]
    warnings: tuple[str, ...] = ()
    manifest: dict = dc_field(default_factory=dict)
    rejected_frames: tuple[tuple[int, str], ...] = ()
    rejected_joints: tuple[tuple[int, str], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))
        if self.grid is not None:
            object.__setattr__(self, "grid", _frozen_array(self.grid))
        object.__setattr__(self, "frames", tuple(self.frames))
        object.__setattr__(self, "warnings", tuple(self.warnings))
        object.__setattr__(self, "rejected_frames", tuple(self.rejected_frames))
        object.__setattr__(self, "rejected_joints", tuple(self.rejected_joints))

    def frames_of(self, session: str) -> tuple[Frame, ...]:
        """The frames of one session, in manifest order.

        Parameters
        ----------
        session : {"planned", "actual"}

        Returns
        -------
        tuple of Frame
        """
        if session not in SESSIONS:
            raise ValueError(f"unknown session {session!r}; expected one of {SESSIONS}")
        return tuple(f for f in self.frames if f.session == session)

    def pairs(self) -> list[tuple[Frame, Frame]]:
        """Planned and actual frames of the same grid point, by increasing point.

        Points present in only one session are left out (the loader warned about them).

        Returns
        -------
        list of (Frame, Frame)
            ``(planned, actual)`` pairs.
        """
        actual = {f.point: f for f in self.frames if f.session == "actual"}
        planned = sorted((f for f in self.frames if f.session == "planned"), key=lambda f: f.point)
        return [(p, actual[p.point]) for p in planned if p.point in actual]

    def image_path(self, frame: Frame) -> Path:
        """Absolute path of a frame's image.

        Parameters
        ----------
        frame : Frame

        Returns
        -------
        Path

        Raises
        ------
        DatasetError
            When the frame has no image.
        """
        if frame.image is None:
            raise DatasetError(
                MANIFEST_NAME, "this frame has no image", frame=frame.index,
                field=f"frames[{frame.index}].image", context=_frame_context(frame.session, frame.point),
            )
        return self.root / posixpath.normpath(frame.image)

    @property
    def n_joints(self) -> int | None:
        """Number of joints: the DH rows, else the joint count of the frames, else None."""
        if self.robot.dh is not None:
            return len(self.robot.dh)
        for f in self.frames:
            if f.joints is not None:
                return int(f.joints.shape[0])
        return None


# --------------------------------------------------------------------------- validation helpers


def _typename(x: Any) -> str:
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "a boolean"
    if isinstance(x, (int, float)):
        return "a number"
    if isinstance(x, str):
        return "a string"
    if isinstance(x, dict):
        return "an object"
    if isinstance(x, list):
        return "a list"
    return type(x).__name__


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _frame_context(session: Any, point: Any) -> str | None:
    bits = []
    if isinstance(session, str) and session in SESSIONS:
        bits.append(session)
    if isinstance(point, int) and not isinstance(point, bool) and point >= 0:
        bits.append(f"point {point}")
    return ", ".join(bits) or None


def _index_str(idx) -> str:
    return "".join(f"[{int(i)}]" for i in idx)


class _Checker:
    """Raises :class:`DatasetError` about one file; optionally about one frame."""

    def __init__(self, file: str, frame: int | None = None, context: str | None = None,
                 notes: list | None = None) -> None:
        self.file = file
        self.frame = frame
        self.context = context
        self.notes: list[str] = [] if notes is None else notes  # non-fatal findings, shared with for_frame

    def for_frame(self, index: int, context: str | None) -> "_Checker":
        return _Checker(self.file, index, context, self.notes)

    def error(self, field: str | None, reason: str, cls: type = DatasetError, file: str | None = None) -> DatasetError:
        return cls(file or self.file, reason, frame=self.frame, field=field, context=self.context)

    # -- fields
    def keys(self, obj: dict, schema: str, path: str) -> None:
        """Refuse a key of ``obj`` that the format does not define (``x-`` keys excepted)."""
        allowed = MANIFEST_KEYS[schema]
        for k in obj:
            if k in allowed or k.startswith(EXTENSION_PREFIX):
                continue
            near = [a for a in allowed if a.lower() == k.lower()] or difflib.get_close_matches(k, allowed, n=1, cutoff=0.6)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise self.error(f"{path}.{k}" if path else k,
                             f"unknown key {k!r}{hint} (accepted here: {', '.join(allowed)}; "
                             f"or a key starting with {EXTENSION_PREFIX!r} for your own notes)")

    def bounded(self, problem: str | None, path: str) -> None:
        """Refuse a value that :mod:`pipeline.io.limits` found implausible."""
        if problem is not None:
            raise self.error(path, problem)

    def require(self, obj: dict, key: str, path: str) -> Any:
        if key not in obj:
            raise self.error(path, "required field is missing")
        if obj[key] is None:
            raise self.error(path, "required field is null")
        return obj[key]

    def obj(self, v: Any, path: str) -> dict:
        if not isinstance(v, dict):
            raise self.error(path, f"expected an object, got {_typename(v)}")
        return v

    def number(self, v: Any, path: str, *, positive: bool = False, nonneg: bool = False) -> float:
        if not _is_number(v):
            raise self.error(path, f"expected a number, got {_typename(v)}")
        try:
            x = float(v)
        except OverflowError:
            raise self.error(path, "number too large") from None
        if not np.isfinite(x):
            raise self.error(path, f"expected a finite number, got {x!r}")
        if positive and not x > 0:
            raise self.error(path, f"must be > 0, got {v!r}")
        if nonneg and not x >= 0:
            raise self.error(path, f"must be >= 0, got {v!r}")
        return x

    def integer(self, v: Any, path: str, *, minimum: int | None = None) -> int:
        if not _is_number(v):
            raise self.error(path, f"expected an integer, got {_typename(v)}")
        if isinstance(v, float):
            if not np.isfinite(v) or v != int(v):
                raise self.error(path, f"expected an integer, got {v!r}")
            v = int(v)
        if minimum is not None and v < minimum:
            raise self.error(path, f"must be >= {minimum}, got {v}")
        return int(v)

    def string(self, v: Any, path: str) -> str:
        if not isinstance(v, str):
            raise self.error(path, f"expected a string, got {_typename(v)}")
        return v

    def array(self, v: Any, path: str, what: str) -> np.ndarray:
        """Nested lists of numbers -> float64 array (finite)."""
        if not isinstance(v, list):
            raise self.error(path, f"expected {what}, got {_typename(v)}")

        def walk(x: Any, idx: tuple) -> None:
            if isinstance(x, list):
                for i, y in enumerate(x):
                    walk(y, idx + (i,))
            elif not _is_number(x):
                raise self.error(path, f"expected {what}, found {_typename(x)} at {_index_str(idx)}")

        walk(v, ())
        try:
            a = np.array(v, dtype=float)
        except OverflowError:
            raise self.error(path, "number too large") from None
        except ValueError:
            raise self.error(path, f"expected {what}, got nested lists of unequal lengths") from None
        bad = ~np.isfinite(a)
        if bad.any():
            raise self.error(path, f"contains NaN or infinity (at {_index_str(np.argwhere(bad)[0])})")
        return a

    def matrix(self, v: Any, path: str, shape: tuple[int, int]) -> np.ndarray:
        what = f"a {shape[0]}x{shape[1]} matrix (nested lists of numbers)"
        a = self.array(v, path, what)
        if a.shape != shape:
            raise self.error(path, f"expected {what}, got {_shape_str(a)}")
        return a

    def rigid(self, v: Any, path: str) -> np.ndarray:
        """A rigid 4x4 transform. One written with few decimals (its rotation
        orthonormal only to :data:`ROUNDED_RIGIDITY_TOL`) is accepted, replaced by
        the nearest rotation (SVD), and noted; anything further off is refused."""
        T = self.matrix(v, path, (4, 4))
        try:
            return check_rigid(T, name=path.rsplit(".", 1)[-1])
        except ValueError as strict:
            try:
                check_rigid(T, name=path.rsplit(".", 1)[-1], tol=ROUNDED_RIGIDITY_TOL)
            except ValueError:
                raise self.error(path, str(strict)) from None
        R = nearest_rotation(T[:3, :3])
        err = float(np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max())
        self.notes.append(f"{self.file}: field '{path}': rotation orthonormal only to {err:.2g} (rounded?); "
                          "replaced by the nearest rotation")
        out = np.eye(4)
        out[:3, :3] = R
        out[:3, 3] = T[:3, 3]
        return out

    def relpath(self, v: Any, path: str) -> str:
        """A path that stays inside the dataset folder (lexically); returns it normalised."""
        rel = self.string(v, path)
        if rel == "":
            raise self.error(path, "empty path")
        if "\0" in rel:
            raise self.error(path, "path contains a NUL character")
        if "\\" in rel:
            raise self.error(path, f"path {rel!r} uses '\\'; use '/' as the separator")
        if PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).drive:
            raise self.error(path, f"path {rel!r} is absolute; paths are relative to the dataset folder")
        norm = posixpath.normpath(rel)
        if norm == ".." or norm.startswith("../"):
            raise self.error(path, f"path {rel!r} leaves the dataset folder through '..'")
        if norm == ".":
            raise self.error(path, f"path {rel!r} names the dataset folder itself, not a file")
        return norm


class _Gather:
    """Where the checks of a manifest's independent parts report: the first problem raised
    (``sink`` None: :func:`load_dataset`), or every one gathered into ``sink`` and checking
    going on with the next part (``basecal validate``); :meth:`done` then raises the first.

    A part that depends on a refused one (the target on the camera) is not checked; a problem
    in a field already refused (NaN found once by the whole-manifest scan, again by its part)
    is not listed twice."""

    def __init__(self, sink: list | None) -> None:
        self.sink = sink

    @contextlib.contextmanager
    def part(self):
        """Checks of one part: with a sink, a :class:`DatasetError` raised inside is gathered."""
        if self.sink is None:
            yield
            return
        try:
            yield
        except DatasetError as e:
            self.add(e)

    def add(self, e: DatasetError) -> None:
        def nested(a: str | None, b: str | None) -> bool:
            return a is not None and b is not None and (a == b or b.startswith((a + ".", a + "[")))
        if not any(o.file == e.file and (nested(o.field, e.field) or nested(e.field, o.field)) for o in self.sink):
            self.sink.append(e)

    def done(self) -> None:
        """Raise the first gathered problem, if any."""
        if self.sink:
            raise self.sink[0]


def _shape_str(a: np.ndarray) -> str:
    if a.ndim == 1:
        return f"a list of {a.shape[0]} numbers"
    if a.ndim == 2:
        return f"{a.shape[0]}x{a.shape[1]}"
    if a.ndim == 0:
        return "a number"
    return f"an array of shape {a.shape}"


def _find_nonfinite(x: Any, path: str, idx: str = "") -> tuple[str, str] | None:
    """First non-finite float in a JSON value: ``(field path, list index suffix)`` or None.

    ``{"robot": {"dh": [{"a": nan}]}}`` gives ``("robot.dh[0].a", "")``;
    ``{"camera": {"K": [[nan, ...]]}}`` gives ``("camera.K", "[0][0]")``.
    """
    if isinstance(x, float):
        return None if np.isfinite(x) else (path, idx)
    if isinstance(x, dict):
        for k, v in x.items():
            r = _find_nonfinite(v, f"{path}{idx}.{k}" if (path or idx) else str(k))
            if r:
                return r
    elif isinstance(x, list):
        for i, v in enumerate(x):
            r = _find_nonfinite(v, path, f"{idx}[{i}]")
            if r:
                return r
    return None


# --------------------------------------------------------------------------- the validator


def _build_dataset(
    m: Any,
    root: Path,
    source: _DiskSource | _MemorySource,
    on_bad_frame: str,
    file: str = MANIFEST_NAME,
    max_frames: int | None = None,
    progress=None,
    problems: list | None = None,
) -> tuple[Dataset, list[str]]:
    """Validate a parsed manifest; return the Dataset and its warnings.

    With ``problems`` (a list), every independent problem is gathered there
    and the first raised at the end (:class:`_Gather`), not only the first."""
    if on_bad_frame not in ("raise", "drop"):
        raise ValueError(f"on_bad_frame must be 'raise' or 'drop', got {on_bad_frame!r}")
    notes: list[str] = []
    c = _Checker(file, notes=notes)
    if not isinstance(m, dict):
        raise c.error(None, f"the manifest must be a JSON object, got {_typename(m)}")

    # format / version first: a future version may legitimately differ everywhere else
    fmt = c.require(m, "format", "format")
    if fmt != FORMAT:
        raise c.error("format", f"unknown format {fmt!r}; expected {FORMAT!r}")
    ver = c.require(m, "version", "version")
    if not (isinstance(ver, int) and not isinstance(ver, bool) and ver == VERSION):
        raise c.error("version", f"unsupported version {ver!r}; this basecal reads version {VERSION}")
    g = _Gather(problems)
    with g.part():
        c.keys(m, "", "")

    # NaN / infinity anywhere outside frames[] (frames are checked one by one)
    bad = _find_nonfinite({k: v for k, v in m.items() if k != "frames"}, "")
    if bad:
        with g.part():
            raise c.error(bad[0], "contains NaN or infinity" + (f" (at {bad[1]})" if bad[1] else ""))

    name = root.name
    if m.get("name") is not None:
        with g.part():
            name = c.string(m["name"], "name")

    camera = target = None
    with g.part():
        camera = _camera(c, c.obj(c.require(m, "camera", "camera"), "camera"))
    if camera is not None:  # the target is checked against the camera
        with g.part():
            target = _target(c, c.obj(c.require(m, "target", "target"), "target"), camera)
    robot, joint_bounds, joints_from, bounds_from = None, None, None, None
    with g.part():
        robot, joint_bounds, joints_from, bounds_from = _robot(c, c.obj(c.require(m, "robot", "robot"), "robot"),
                                                               source)

    # grid
    grid = None
    if m.get("grid") is not None:
        with g.part():
            grid = _grid(c, m["grid"])

    noise = None
    with g.part():
        noise = _noise(c, m.get("noise"))

    # frames
    frames_raw: list = []
    with g.part():
        raw = c.require(m, "frames", "frames")
        if not isinstance(raw, list):
            raise c.error("frames", f"expected a list of frames, got {_typename(raw)}")
        frames_raw = raw
    cap = _FRAME_CAP.get() if max_frames is None else max_frames
    if len(frames_raw) > cap:
        raise c.error("frames", f"{len(frames_raw)} frames exceed the cap of {cap} (a guard against runaway "
                                "input; raise it with --max-frames N)")
    # a URDF's joint count is checked when its robot is built (pipeline.robot.urdf names the chain)
    n_joints = len(robot.dh) if robot is not None and robot.dh is not None else None
    seen: dict[tuple[str, int], int] = {}
    frames: list[Frame] = []
    rejected: list[tuple[int, str]] = []
    rejected_joints: list[tuple[int, str]] = []
    for i, fr in enumerate(frames_raw):
        if progress is not None and i % 1000 == 0:
            progress(i, len(frames_raw))
        with g.part():  # a frame's problems: the next frame is still checked (validate)
            n_joints, joints_from = _frame(c, i, fr, frames, seen, rejected, rejected_joints, notes, n_joints,
                                           joints_from, grid, camera, joint_bounds, bounds_from, source, on_bad_frame)

    js = None if noise is None else noise["joint_std"]
    if isinstance(js, np.ndarray) and n_joints is not None and js.shape[0] != n_joints:
        with g.part():
            raise c.error("noise.joint_std", f"expected {n_joints} numbers ({joints_from}), got {js.shape[0]}")
    g.done()

    # pairing
    by_session = {s: {f.point: f.index for f in frames if f.session == s} for s in SESSIONS}
    for s, other in (("planned", "actual"), ("actual", "planned")):
        lonely = sorted(p for p in by_session[s] if p not in by_session[other])
        if lonely:
            where = ", ".join(f"{p} (frames[{by_session[s][p]}])" for p in lonely)
            notes.append(f"{file}: unpaired: point(s) {where} have a {s} frame but no {other} frame; left out of pairs()")
    if not frames:
        notes.append(f"{file}: the dataset has no usable frames")

    ds = Dataset(
        root=root,
        name=name,
        camera=camera,
        target=target,
        robot=robot,
        grid=grid,
        noise=noise,
        frames=tuple(frames),
        warnings=tuple(notes),
        manifest=m,
        rejected_frames=tuple(rejected),
        rejected_joints=tuple(rejected_joints),
    )
    return ds, notes


def _frame(c: _Checker, i: int, fr: Any, frames: list, seen: dict, rejected: list, rejected_joints: list,
           notes: list, n_joints: int | None, joints_from: str | None, grid, camera, joint_bounds, bounds_from,
           source, on_bad_frame: str) -> tuple[int | None, str | None]:
    """Check ``frames[i]``: append its :class:`Frame` to ``frames`` (or, with ``on_bad_frame='drop'``,
    a droppable problem to ``rejected``); return the joint count (``n_joints``, and where it came from)."""
    fp = f"frames[{i}]"
    raw_session = fr.get("session") if isinstance(fr, dict) else None
    raw_point = fr.get("point") if isinstance(fr, dict) else None
    if isinstance(raw_point, float) and np.isfinite(raw_point) and raw_point == int(raw_point):
        raw_point = int(raw_point)
    fc = c.for_frame(i, _frame_context(raw_session, raw_point))
    if not isinstance(fr, dict):
        raise fc.error(fp, f"expected an object, got {_typename(fr)}")
    fc.keys(fr, "frames[]", fp)
    session = fc.require(fr, "session", f"{fp}.session")
    if session not in SESSIONS:
        raise fc.error(f"{fp}.session", f"unknown session {session!r}; expected 'planned' or 'actual'")
    point = fc.integer(fc.require(fr, "point", f"{fp}.point"), f"{fp}.point", minimum=0)
    if point > limits.MAX_POINT_INDEX:
        raise fc.error(f"{fp}.point", f"point {point} is beyond the largest index {limits.MAX_POINT_INDEX}")
    if grid is not None and point >= grid.shape[0]:
        raise fc.error(f"{fp}.point", f"point {point} is beyond the grid ({grid.shape[0]} points: 0..{grid.shape[0] - 1})")
    if (session, point) in seen:
        raise fc.error(
            f"{fp}.point", f"duplicate (session, point) = ({session}, {point}): also frames[{seen[(session, point)]}]"
        )
    seen[(session, point)] = i
    image = fr.get("image")
    image_norm = None
    if image is not None:
        image_norm = fc.relpath(image, f"{fp}.image")
        if not source.contained(image_norm):
            raise fc.error(f"{fp}.image", f"path {image!r} resolves outside the dataset folder (a symlink?)")
    joints_raw = fr.get("joints")
    if joints_raw is not None:
        if not isinstance(joints_raw, list) or not all(_is_number(q) for q in joints_raw):
            raise fc.error(f"{fp}.joints", "expected a list of numbers, one a joint")
        if n_joints is None:
            n_joints, joints_from = len(joints_raw), f"as in frames[{i}]"
        if len(joints_raw) != n_joints:
            raise fc.error(f"{fp}.joints", f"expected {n_joints} numbers ({joints_from}), got {len(joints_raw)}")
    if image is None and joints_raw is None:
        raise fc.error(f"{fp}.image", "the frame has neither an image nor joints: it needs at least one")
    # per-frame (droppable) problems
    try:
        bad = _find_nonfinite(fr, fp)
        if (bad and on_bad_frame == "drop" and bad[0] == f"{fp}.joints" and image_norm is not None
                and _find_nonfinite({k: v for k, v in fr.items() if k != "joints"}, fp) is None):
            # only the joints are bad: the frame keeps its image for the camera
            e = fc.error(bad[0], "contains NaN or infinity" + (f" (at {bad[1]})" if bad[1] else ""), BadFrameError)
            rejected_joints.append((i, str(e)))
            notes.append(f"{e} (joints dropped, image kept)")
            joints_raw, bad = None, None
        if bad:
            raise fc.error(bad[0], "contains NaN or infinity" + (f" (at {bad[1]})" if bad[1] else ""), BadFrameError)
        if image_norm is not None and source.check_images and camera is not None:
            try:
                w, h = source.image_size(image_norm, camera.image_size)
            except _ImageProblem as e:
                raise fc.error(f"{fp}.image", str(e), BadFrameError, file=image_norm) from None
            if (w, h) != camera.image_size:
                raise fc.error(
                    f"{fp}.image",
                    f"image is {w}x{h}, expected {camera.image_size[0]}x{camera.image_size[1]} (camera.image_size)",
                    BadFrameError,
                    file=image_norm,
                )
    except BadFrameError as e:
        if on_bad_frame == "raise":
            raise
        rejected.append((i, str(e)))
        notes.append(f"{e} (frame dropped)")
        return n_joints, joints_from
    try:
        joints = None if joints_raw is None else np.array(joints_raw, dtype=float)
    except OverflowError:
        raise fc.error(f"{fp}.joints", "number too large") from None
    if joints is not None:
        bounds = joint_bounds
        if bounds is None or len(bounds) != len(joints):
            bounds = limits.joint_bounds(["revolute"] * len(joints), None)
        out = limits.joint_problem(joints, bounds, bounds_from or "no limits stated: |q| <= 2 pi rad")
        if out is not None:
            raise fc.error(f"{fp}.joints", out[1])
    frames.append(Frame(index=i, session=session, point=point, image=image, joints=joints))
    return n_joints, joints_from


def _grid(c: _Checker, raw: Any) -> np.ndarray:
    grid = c.array(raw, "grid", "an (M, 3) list of points")
    if grid.ndim != 2 or grid.shape[1] != 3 or grid.shape[0] == 0:
        raise c.error("grid", f"expected an (M, 3) list of points, got {_shape_str(grid)}")
    with np.errstate(over="ignore"):
        far = np.flatnonzero(~(np.linalg.norm(grid, axis=1) <= limits.WORKSPACE_MM))
    if far.size:
        c.bounded(f"point {int(far[0])}: " + limits.translation_problem(grid[far[0]]), "grid")
    return grid


def _camera(c: _Checker, cam: dict) -> CameraSpec:
    c.keys(cam, "camera", "camera")
    size_raw = c.require(cam, "image_size", "camera.image_size")
    if not (isinstance(size_raw, list) and len(size_raw) == 2):
        raise c.error("camera.image_size", f"expected [width, height], got {size_raw!r}")
    image_size = tuple(c.integer(v, "camera.image_size", minimum=1) for v in size_raw)
    c.bounded(limits.image_size_problem(*image_size), "camera.image_size")
    K = c.matrix(c.require(cam, "K", "camera.K"), "camera.K", (3, 3))
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise c.error("camera.K", f"not a camera matrix: fx = {float(K[0, 0])!r} and fy = {float(K[1, 1])!r} must be > 0")
    if not (np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0, atol=1e-9) and abs(K[1, 0]) <= 1e-9):
        raise c.error(
            "camera.K", f"not a camera matrix: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
        )
    c.bounded(limits.intrinsics_problem(K, image_size), "camera.K")
    if cam.get("dist") is None:
        dist = np.zeros(5)
    else:
        dist = c.array(cam["dist"], "camera.dist", "a list of numbers")
        if dist.ndim != 1 or dist.shape[0] not in DIST_COUNTS:
            raise c.error(
                "camera.dist", f"expected 4, 5, 8, 12 or 14 distortion coefficients, got {_shape_str(dist)}"
            )
        c.bounded(limits.distortion_problem(K, dist, image_size), "camera.dist")
    T_base_camera = c.rigid(c.require(cam, "T_base_camera", "camera.T_base_camera"), "camera.T_base_camera")
    c.bounded(limits.translation_problem(T_base_camera[:3, 3]), "camera.T_base_camera")
    port = None if cam.get("port") is None else _port(c, cam["port"], K, image_size)
    return CameraSpec(image_size=image_size, K=K, dist=dist, T_base_camera=T_base_camera, port=port)


#: Refractive indices accepted for a port's media (``camera.port``): vacuum 1 to dense flint glass 2.
PORT_INDEX_RANGE = (1.0, 2.0)
#: Largest angle between a port's normal and the optical axis (``camera.port.normal``), rad (20 deg).
PORT_NORMAL_MAX_RAD = 0.35


def _port(c: _Checker, raw: Any, K: np.ndarray, image_size: tuple[int, int]) -> CameraPort:
    """``camera.port``: a flat port, its indices in :data:`PORT_INDEX_RANGE`, every image corner's ray through it."""
    p = c.obj(raw, "camera.port")
    c.keys(p, "camera.port", "camera.port")
    lengths = {}
    for key in ("distance_mm", "glass_mm"):
        path = f"camera.port.{key}"
        lengths[key] = c.number(c.require(p, key, path), path, positive=True)
        c.bounded(limits.length_problem(lengths[key]), path)
    lo, hi = PORT_INDEX_RANGE
    n = {"n_air": 1.0}
    for key in ("n_glass", "n_water", "n_air"):
        path = f"camera.port.{key}"
        if key == "n_air" and p.get(key) is None:
            continue
        n[key] = c.number(c.require(p, key, path), path)
        if not lo <= n[key] <= hi:
            raise c.error(path, f"refractive index {n[key]:g} is outside [{lo:g}, {hi:g}]")
    normal = (0.0, 0.0)
    if p.get("normal") is not None:
        a = c.array(p["normal"], "camera.port.normal", "[rx, ry] (rad)")
        if a.shape != (2,):
            raise c.error("camera.port.normal", f"expected [rx, ry] (rad), got {_shape_str(a)}")
        if not float(np.hypot(*a)) <= PORT_NORMAL_MAX_RAD:
            raise c.error("camera.port.normal", f"the normal is {float(np.hypot(*a)):.4g} rad off the optical axis; "
                          f"expected a small rotation, at most {PORT_NORMAL_MAX_RAD:g} rad")
        normal = (float(a[0]), float(a[1]))
    port = CameraPort(FlatPort(d=lengths["distance_mm"], t=lengths["glass_mm"], **n), normal)
    w, h = image_size
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    try:
        unproject_port(K, port, corners)
    except ValueError as exc:
        raise c.error("camera.port", f"the rays of the image corners do not pass the port ({exc})") from None
    return port


def port_json(port: CameraPort) -> dict:
    """``camera.port`` of a :class:`cameras.refraction.CameraPort` (``n_air`` and ``normal`` only when not the default)."""
    f = port.flat
    out = {"distance_mm": float(f.d), "glass_mm": float(f.t), "n_glass": float(f.n_glass), "n_water": float(f.n_water)}
    if f.n_air != 1.0:
        out["n_air"] = float(f.n_air)
    if port.tilted:
        out["normal"] = [float(x) for x in port.normal]
    return out


def _target(c: _Checker, tgt: dict, camera: CameraSpec) -> TargetSpec:
    c.keys(tgt, "target", "target")
    shape = c.require(tgt, "shape", "target.shape")
    if shape not in ("sphere", "disc"):
        raise c.error("target.shape", f"unknown shape {shape!r}; expected 'sphere' or 'disc'")
    radius = c.number(c.require(tgt, "radius", "target.radius"), "target.radius", positive=True)
    c.bounded(limits.length_problem(radius, limits.TARGET_RADIUS_MAX_MM), "target.radius")
    area_law = None
    if tgt.get("area_law") is not None:
        al = c.obj(tgt["area_law"], "target.area_law")
        c.keys(al, "target.area_law", "target.area_law")
        A0 = c.number(c.require(al, "A0", "target.area_law.A0"), "target.area_law.A0", positive=True)
        z0 = c.number(c.require(al, "z0", "target.area_law.z0"), "target.area_law.z0", positive=True)
        c.bounded(limits.length_problem(z0), "target.area_law.z0")
        if shape == "sphere" and not z0 > radius:
            raise c.error("target.area_law.z0", f"z0 = {z0:g} mm must exceed the sphere's radius {radius:g} mm")
        c.bounded(limits.area_law_problem(camera.K, shape, radius, A0, z0), "target.area_law.A0")
        area_law = AreaLaw(A0=A0, z0=z0)
    return TargetSpec(shape=shape, radius=radius, area_law=area_law)


def _robot(c: _Checker, rob: dict, source) -> tuple[RobotSpec, np.ndarray | None, str | None, str | None]:
    """The robot, the accepted range of each joint's reading (None: joint count not known
    from the robot), where the joint count and where that range come from."""
    c.keys(rob, "robot", "robot")
    rname = rob.get("name")
    if rname is not None:
        rname = c.string(rname, "robot.name")
    if rob.get("dh") is None and rob.get("urdf") is None:
        raise c.error("robot.dh", "required field is missing: the robot needs 'dh' rows or a 'urdf' file")
    dh = None
    bounds = None
    count_from = bounds_from = None
    if rob.get("dh") is not None:
        rows = rob["dh"]
        if not isinstance(rows, list) or not rows:
            raise c.error("robot.dh", f"expected a non-empty list of DH rows, got {_typename(rows) if not isinstance(rows, list) else 'an empty list'}")
        dh = []
        for j, row in enumerate(rows):
            p = f"robot.dh[{j}]"
            c.obj(row, p)
            c.keys(row, "robot.dh[]", p)
            out = {k: c.number(c.require(row, k, f"{p}.{k}"), f"{p}.{k}") for k in ("a", "alpha", "d")}
            out["offset"] = 0.0 if row.get("offset") is None else c.number(row["offset"], f"{p}.offset")
            for k in ("a", "d"):
                c.bounded(limits.length_problem(out[k]), f"{p}.{k}")
            for k in ("alpha", "offset"):
                if abs(out[k]) > limits.JOINT_MAX_RAD:
                    raise c.error(f"{p}.{k}", f"{out[k]:.6g} rad is beyond +-2 pi (angles are radians: degrees?)")
            if row.get("name") is not None:
                out["name"] = c.string(row["name"], f"{p}.name")
            dh.append(out)
        bounds = limits.joint_bounds(["revolute"] * len(dh), None)
        count_from = "one per robot.dh row"
        bounds_from = "no robot.joint_limits: |q| <= 2 pi rad"
    urdf = tip = None
    if rob.get("urdf") is not None:
        urdf_norm = c.relpath(rob["urdf"], "robot.urdf")
        urdf = rob["urdf"]
        if not source.contained(urdf_norm):
            raise c.error("robot.urdf", f"path {urdf!r} resolves outside the dataset folder (a symlink?)")
        tip = c.string(c.require(rob, "tip", "robot.tip"), "robot.tip")
        if not tip:
            raise c.error("robot.tip", "empty link name")
        try:
            text = source.urdf_text(urdf_norm)
        except _ImageProblem as e:
            raise c.error("robot.urdf", f"URDF file {urdf!r}: {e}") from None
        chain = _check_urdf(c, urdf, text, tip)
        if dh is None and chain is not None:
            types = [t for t, _ in chain]
            bounds = limits.joint_bounds(types, np.array([lim for _, lim in chain]).reshape(-1, 2))
            count_from = f"one per actuated joint of {urdf!r} from its root link to {tip!r}"
            bounds_from = f"the limits of {urdf!r}; 2 pi rad where it states none"
    elif rob.get("tip") is not None:
        c.string(rob["tip"], "robot.tip")
        tip = rob["tip"]
    if rob.get("joint_limits") is not None:
        lim = c.array(rob["joint_limits"], "robot.joint_limits", "an (n, 2) list of [lower, upper], rad")
        if lim.ndim != 2 or lim.shape[1] != 2 or not np.all(lim[:, 0] < lim[:, 1]):
            raise c.error("robot.joint_limits", "expected an (n, 2) list of [lower, upper] with lower < upper, rad")
        if dh is None:
            raise c.error("robot.joint_limits", "applies to robot.dh only (a URDF states its own limits)")
        if lim.shape[0] != len(dh):
            raise c.error("robot.joint_limits", f"expected {len(dh)} rows (one per robot.dh row), got {lim.shape[0]}")
        if np.abs(lim).max() > limits.JOINT_MAX_RAD * 4:
            raise c.error("robot.joint_limits", "limits beyond +-8 pi rad (radians expected: degrees?)")
        bounds = limits.joint_bounds(["revolute"] * len(dh), lim)
        bounds_from = "robot.joint_limits"
    T_base_link0 = np.eye(4) if rob.get("T_base_link0") is None else c.rigid(rob["T_base_link0"], "robot.T_base_link0")
    T_flange_tool = (
        np.eye(4) if rob.get("T_flange_tool") is None else c.rigid(rob["T_flange_tool"], "robot.T_flange_tool")
    )
    c.bounded(limits.translation_problem(T_base_link0[:3, 3]), "robot.T_base_link0")
    c.bounded(limits.translation_problem(T_flange_tool[:3, 3]), "robot.T_flange_tool")
    spec = RobotSpec(
        name=rname, dh=dh, urdf=urdf, tip=tip, T_base_link0=T_base_link0, T_flange_tool=T_flange_tool, raw=rob
    )
    return spec, bounds, count_from, bounds_from


def _noise(c: _Checker, nz: Any) -> dict:
    noise: dict = {"pixel_std": None, "joint_std": None}
    if nz is None:
        return noise
    nz = c.obj(nz, "noise")
    c.keys(nz, "noise", "noise")
    if nz.get("pixel_std") is not None:
        noise["pixel_std"] = c.number(nz["pixel_std"], "noise.pixel_std", nonneg=True)
        if noise["pixel_std"] > limits.PIXEL_STD_MAX_PX:
            raise c.error("noise.pixel_std", f"{noise['pixel_std']:g} px is beyond {limits.PIXEL_STD_MAX_PX:g} px "
                                             "(the one-sigma of a target centroid)")
    js = nz.get("joint_std")
    if js is not None:
        if isinstance(js, list):
            arr = c.array(js, "noise.joint_std", "a number or a list of numbers, one a joint")
            if arr.ndim != 1 or (arr < 0).any():
                raise c.error("noise.joint_std", "expected a list of numbers >= 0, one a joint")
            noise["joint_std"] = _frozen_array(arr)
        else:
            noise["joint_std"] = c.number(js, "noise.joint_std", nonneg=True)
        if np.max(noise["joint_std"]) > limits.JOINT_STD_MAX_RAD:
            raise c.error("noise.joint_std", f"{float(np.max(noise['joint_std'])):g} is beyond "
                                             f"{limits.JOINT_STD_MAX_RAD:g} rad (an encoder's one-sigma; radians: degrees?)")
    return noise


def _check_urdf(c: _Checker, urdf: str, text: bytes, tip: str) -> list[tuple[str, list[float]]] | None:
    """Check the URDF's XML and tip; return the actuated joints from its root to ``tip``
    as ``(type, [lower, upper])`` (mm for prismatic joints), or None when the chain is
    not a plain one (``pipeline.robot.urdf`` then says why when the robot is built)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise c.error("robot.urdf", f"URDF file {urdf!r} is not valid XML ({e})") from None
    if root.tag != "robot":
        raise c.error("robot.urdf", f"URDF file {urdf!r}: root element is <{root.tag}>, expected <robot>")
    links = {el.get("name") for el in root.iter("link")}
    if tip not in links:
        raise c.error("robot.tip", f"{tip!r} is not a link of {urdf!r}")
    parent_of: dict[str, ET.Element] = {}
    for j in root.findall("joint"):
        child = j.find("child")
        if child is None or child.get("link") in parent_of:
            return None
        parent_of[child.get("link")] = j
    chain: list[tuple[str, list[float]]] = []
    link, seen = tip, {tip}
    while link in parent_of:
        j = parent_of[link]
        kind = j.get("type")
        if kind in ("revolute", "continuous", "prismatic"):
            scale = 1000.0 if kind == "prismatic" else 1.0  # URDF lengths are metres (REP 103)
            lim = j.find("limit")
            bounds = [-np.inf, np.inf]
            for k, attr in enumerate(("lower", "upper")):
                try:
                    v = float(lim.get(attr)) * scale if lim is not None and lim.get(attr) is not None else None
                except ValueError:
                    v = None
                if v is not None and np.isfinite(v):
                    bounds[k] = v
            chain.append((kind, bounds))
        elif kind != "fixed":
            return None
        parent = j.find("parent")
        link = parent.get("link") if parent is not None else None
        if link is None or link in seen:
            return None
        seen.add(link)
    chain.reverse()
    return chain or None


def _parse_json(data: bytes, file: str) -> Any:
    def no_duplicates(pairs):
        out = {}
        for k, v in pairs:
            if k in out:
                raise DatasetError(file, f"invalid JSON: duplicate key {k!r} in an object", field=k)
            out[k] = v
        return out

    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise DatasetError(file, f"not UTF-8 text (bad byte at offset {e.start})") from None
    try:
        return json.loads(text, object_pairs_hook=no_duplicates)
    except json.JSONDecodeError as e:
        raise DatasetError(file, f"invalid JSON: {e.msg}", line=e.lineno, column=e.colno) from None
    except RecursionError:
        raise DatasetError(file, "invalid JSON: nested too deeply") from None


# --------------------------------------------------------------------------- public: loading


def _locate(path: str | os.PathLike) -> tuple[Path, Path]:
    p = Path(path)
    if p.is_file() and p.name == MANIFEST_NAME:
        p = p.parent
    if not p.exists():
        raise DatasetError(str(p), "no such dataset folder")
    if not p.is_dir():
        raise DatasetError(str(p), f"not a dataset folder (expected a folder holding {MANIFEST_NAME})")
    root = p.absolute()
    mpath = root / MANIFEST_NAME
    if not mpath.is_file():
        raise DatasetError(MANIFEST_NAME, f"missing from {root} (every dataset folder needs its manifest)")
    return root, mpath


def load_dataset(
    path: str | os.PathLike, *, check_images: bool = True, on_bad_frame: str = "raise",
    max_frames: int | None = None,
    progress=None,
    problems: list | None = None,
) -> Dataset:
    """Load and validate a dataset folder.

    Parameters
    ----------
    path : str or path-like
        The dataset folder (or its ``dataset.json``).
    check_images : bool
        When True (default) every referenced image must exist, be a complete
        PNG/TIFF/JPEG and have ``camera.image_size`` (PNG and JPEG: header and
        integrity checks without decoding pixels). When False images are not
        opened; their paths are still checked to stay inside the folder.
    on_bad_frame : {"raise", "drop"}
        What to do with a problem confined to one frame (non-finite joints;
        a missing, unreadable or wrongly sized image): raise a
        :class:`BadFrameError` (default), or leave the frame out, record
        ``(index, reason)`` in :attr:`Dataset.rejected_frames` and a line in
        :attr:`Dataset.warnings`, and go on.
    max_frames : int, optional
        Refuse a manifest of more frames (default
        :data:`pipeline.io.limits.MAX_FRAMES`, or what an enclosing
        :func:`frame_cap` says).
    progress : callable, optional
        Called as ``progress(done, total)`` every 1000 frames checked (a
        progress bar for large manifests).
    problems : list, optional
        Gather here every independent problem of the manifest (``basecal
        validate``): each part (top-level keys, camera, target, robot, grid,
        noise, each frame) is checked even after another was refused; a part
        that depends on a refused one (the target on the camera) is not. The
        first is still raised. Without it, checking stops at the first.

    Returns
    -------
    Dataset

    Raises
    ------
    DatasetError
        When the folder or manifest is missing or breaks the format, or a
        value is beyond the plausibility bounds of :mod:`pipeline.io.limits`;
        the message names the file, the frame and the field.

    Warns
    -----
    DatasetWarning
        For each entry of :attr:`Dataset.warnings` (points present in only one
        session, dropped frames).

    Notes
    -----
    Nothing in the folder is modified; ``truth.json`` is never read.
    """
    root, mpath = _locate(path)
    try:
        n_bytes = mpath.stat().st_size
        if n_bytes > limits.MAX_MANIFEST_BYTES:
            raise DatasetError(MANIFEST_NAME, f"{n_bytes} bytes is beyond the largest manifest read "
                                              f"({limits.MAX_MANIFEST_BYTES} bytes)")
        data = mpath.read_bytes()
    except OSError as e:
        raise DatasetError(MANIFEST_NAME, f"cannot be read ({e.strerror or e})") from None
    manifest = _parse_json(data, MANIFEST_NAME)
    ds, notes = _build_dataset(manifest, root, _DiskSource(root, check_images), on_bad_frame, max_frames=max_frames,
                               progress=progress, problems=problems)
    for note in notes:
        warnings.warn(note, DatasetWarning, stacklevel=2)
    return ds


def validate_manifest(
    manifest: dict, root: str | os.PathLike = ".", *, check_images: bool = False, on_bad_frame: str = "raise"
) -> Dataset:
    """Validate a manifest dict against files under ``root`` without reading ``dataset.json``.

    Parameters
    ----------
    manifest : dict
        A parsed manifest (numpy arrays allowed; converted as for writing).
    root : str or path-like
        Folder the manifest's relative paths refer to.
    check_images : bool
        Open and check the referenced images under ``root`` (default False).
    on_bad_frame : {"raise", "drop"}
        As for :func:`load_dataset`.

    Returns
    -------
    Dataset
        The dataset the manifest describes (``root`` as given). Warnings are
        returned in :attr:`Dataset.warnings`, not emitted.
    """
    m = json.loads(json.dumps(_to_jsonable(manifest, MANIFEST_NAME, ""), allow_nan=True))
    root = Path(root).absolute()
    ds, _ = _build_dataset(m, root, _DiskSource(root, check_images), on_bad_frame)
    return ds


def read_image(dataset: Dataset, frame: Frame) -> np.ndarray:
    """Read a frame's image as stored (``cv2.IMREAD_UNCHANGED``).

    Parameters
    ----------
    dataset : Dataset
    frame : Frame
        A frame of ``dataset`` that has an image.

    Returns
    -------
    img : (H, W) or (H, W, C) uint8 or uint16
        Grey or colour (OpenCV channel order, BGR / BGRA), 8 or 16 bit.

    Raises
    ------
    DatasetError
        Naming the image file, the frame and field ``image`` when the frame
        has no image, or the file is missing, unreadable, corrupt, empty,
        truncated, not 8/16-bit, or not of ``camera.image_size``.
    """
    fp = f"frames[{frame.index}].image"
    ctx = _frame_context(frame.session, frame.point)
    if frame.image is None:
        raise DatasetError(MANIFEST_NAME, "this frame has no image", frame=frame.index, field=fp, context=ctx)
    rel = posixpath.normpath(frame.image)

    def err(reason: str) -> DatasetError:
        return BadFrameError(rel, reason, frame=frame.index, field=fp, context=ctx)

    w, h = dataset.camera.image_size
    try:
        data = _read_capped(dataset.image_path(frame), (w, h))
        kind, iw, ih = _image_header(data)  # the header first: nothing is decoded at a wrong size
        if (iw, ih) != (w, h):
            raise _ImageProblem(f"image is {iw}x{ih}, expected {w}x{h} (camera.image_size); not decoded")
        img = _decode(data, kind)
    except _ImageProblem as e:
        raise err(str(e)) from None
    if img.dtype not in (np.uint8, np.uint16):
        raise err(f"expected an 8- or 16-bit image, got {img.dtype}")
    if img.shape[:2] != (h, w):
        raise err(f"image is {img.shape[1]}x{img.shape[0]}, expected {w}x{h} (camera.image_size)")
    return img


def _parse_truth(t: Any, file: str) -> dict:
    c = _Checker(file)
    if not isinstance(t, dict):
        raise c.error(None, f"expected a JSON object, got {_typename(t)}")
    out = dict(t)
    out["T_planned_actual"] = c.rigid(c.require(t, "T_planned_actual", "T_planned_actual"), "T_planned_actual")
    if t.get("joints_true") is not None:
        jt = c.obj(t["joints_true"], "joints_true")
        conv = {}
        for s, rows in jt.items():
            if s not in SESSIONS:
                raise c.error(f"joints_true.{s}", f"unknown session {s!r}; expected 'planned' or 'actual'")
            a = c.array(rows, f"joints_true.{s}", "a list of joint vectors")
            if a.ndim != 2 and a.size:
                raise c.error(f"joints_true.{s}", f"expected a list of joint vectors, got {_shape_str(a)}")
            conv[s] = a
        out["joints_true"] = conv
    return out


def load_truth(path: str | os.PathLike) -> dict:
    """Read a synthetic dataset's ``truth.json`` (accuracy reports and tests only).

    Parameters
    ----------
    path : str or path-like
        The dataset folder or the ``truth.json`` file.

    Returns
    -------
    dict
        ``T_planned_actual`` as a (4, 4) float64 array, ``joints_true`` (when
        present) as ``{session: (N, n) float64}``; every other key as parsed.

    Raises
    ------
    DatasetError
        When the file is missing or malformed.
    """
    p = Path(path)
    if p.is_dir():
        p = p / TRUTH_NAME
    if not p.is_file():
        raise DatasetError(str(p), "no such truth file")
    return _parse_truth(_parse_json(p.read_bytes(), p.name), p.name)


# --------------------------------------------------------------------------- JSON values


def _to_jsonable(x: Any, file: str, path: str) -> Any:
    """numpy arrays/scalars -> lists/Python numbers, tuples -> lists, paths -> str; key order kept."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, (int, float)):
        return x
    if isinstance(x, np.ndarray):
        return _to_jsonable(x.tolist(), file, path)
    if isinstance(x, np.generic):
        return _to_jsonable(x.item(), file, path)
    if isinstance(x, os.PathLike):
        return Path(x).as_posix()
    if isinstance(x, Mapping):
        out = {}
        for k, v in x.items():
            if not isinstance(k, str):
                raise DatasetError(file, f"object keys must be strings, got {k!r}", field=path or None)
            out[k] = _to_jsonable(v, file, f"{path}.{k}" if path else k)
        return out
    if isinstance(x, (list, tuple)):
        return [_to_jsonable(v, file, path) for v in x]
    raise DatasetError(file, f"cannot be written to JSON: {type(x).__name__}", field=path or None)
