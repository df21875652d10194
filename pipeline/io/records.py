"""The dataset format's names, errors and records: what a loaded dataset is made of.

The format's constants (:data:`FORMAT`, :data:`VERSION`, :data:`SESSIONS`,
the file names, :data:`DIST_COUNTS`, :data:`IMAGE_EXTENSIONS` and the keys of
each manifest object, :data:`MANIFEST_KEYS`); the errors, :class:`DatasetError`
(naming the file, the frame and the field; kept through pickling) and its
:class:`BadFrameError`, and the :class:`DatasetWarning`; the frozen records a
loaded folder becomes, :class:`Dataset` with its :class:`CameraSpec`,
:class:`TargetSpec` (and :class:`AreaLaw`), :class:`RobotSpec` and one
:class:`Frame` a frame, compared field by field with arrays by value.

Part of :mod:`pipeline.io.dataset` until it was split by idea; it re-exports
these names (``from pipeline.io.dataset import Dataset`` as before). Records
only: no validation and no file I/O.
"""

from __future__ import annotations

import posixpath
from dataclasses import dataclass, field as dc_field, fields as dc_fields
from pathlib import Path
from typing import Any

import numpy as np

from cameras.refraction import CameraPort

__all__ = [
    "FORMAT", "VERSION", "SESSIONS", "MANIFEST_NAME", "TRUTH_NAME", "DIST_COUNTS", "IMAGE_EXTENSIONS",
    "DatasetError", "BadFrameError", "DatasetWarning", "EXTENSION_PREFIX", "MANIFEST_KEYS",
    "CameraSpec", "AreaLaw", "TargetSpec", "RobotSpec", "Frame", "Dataset",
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


# --------------------------------------------------------------------------- messages


def _frame_context(session: Any, point: Any) -> str | None:
    bits = []
    if isinstance(session, str) and session in SESSIONS:
        bits.append(session)
    if isinstance(point, int) and not isinstance(point, bool) and point >= 0:
        bits.append(f"point {point}")
    return ", ".join(bits) or None
