"""From what a real rig records to a dataset folder: the readers behind ``basecal import``.

A real rig gives image files, a log of joint readings, the camera's
intrinsics from OpenCV's or ROS's calibration tools, the camera's pose on the
base and a URDF (or a DH table). Each reader here turns one such file into
arrays in basecal's conventions (mm, rad, ``T_a_b``) or refuses it with a
:class:`SourceError` naming the file, the row (or line) and the field:

* :func:`read_camera`: OpenCV ``FileStorage`` YAML/XML (``camera_matrix``,
  ``distortion_coefficients``, ``image_width``, ``image_height``, as
  ``cv2.calibrateCamera`` users save them) or a ROS ``camera_info`` YAML
  (``K``, ``D``, ``width``, ``height``, ``distortion_model``; also the
  ``camera_calibration`` file form with ``camera_matrix: {data: ...}``);
* :func:`read_transform`: a 4x4 matrix, ``xyz`` + quaternion, or ``xyz`` +
  ``rpy`` in the ROS convention, YAML or JSON, metres unless stated;
* :func:`read_joints`: CSV (header row of joint names, or positional) or JSON
  lines, rad unless stated;
* :func:`read_dh`: a DH table as CSV or YAML;
* :func:`urdf_robot`: a URDF with its base and tip link names;
* :func:`session_images` and :func:`table_images`: the images, one folder a
  session, or one folder with a table of session and grid point;
* :func:`match_joints`: each image's joint reading, by file name, index or
  timestamp (nearest within a tolerance, refused beyond it).

:func:`import_dataset` puts them together and writes the folder with
:func:`pipeline.io.writer.write_dataset` (the same validation as ``basecal
run``; atomic; images copied or hard-linked byte for byte). Sources are only
read. The conventions are documented in ``docs/your-rig.md``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cameras.transforms import check_rigid, invert_T, quat_to_R
from pipeline.io import limits
from pipeline.io.dataset import (
    DIST_COUNTS,
    FORMAT,
    IMAGE_EXTENSIONS,
    SESSIONS,
    VERSION,
    DatasetError,
)
from pipeline.io.writer import write_dataset

__all__ = [
    "SourceError",
    "CameraIntrinsics",
    "JointRow",
    "JointTable",
    "ImageRef",
    "ImportReport",
    "MATCH_MODES",
    "DEFAULT_TIME_TOLERANCE_S",
    "read_camera",
    "read_transform",
    "rpy_to_R",
    "read_joints",
    "read_dh",
    "urdf_robot",
    "session_images",
    "table_images",
    "match_joints",
    "import_dataset",
]

#: How joint readings are matched to images.
MATCH_MODES = ("auto", "name", "index", "time")
#: Largest time between an image and its joint reading with ``match="time"``, s.
DEFAULT_TIME_TOLERANCE_S = 0.05
#: ROS distortion models and the number of OpenCV coefficients they hold.
ROS_DISTORTION_MODELS = {"plumb_bob": 5, "rational_polynomial": 8}
#: Millimetres a unit.
_UNITS_MM = {"m": 1000.0, "mm": 1.0}
_ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
#: Column names (lower case) with a meaning of their own in a joints table.
_IMAGE_COLS = ("image", "file", "filename", "image_file", "path")
_SESSION_COLS = ("session",)
_INDEX_COLS = ("index", "frame", "idx", "seq")
_TIME_COLS = ("time", "timestamp", "stamp", "t", "time_s")
_POINT_COLS = ("point",)


class SourceError(DatasetError):
    """An import source is malformed; the message names the file, the row and the field.

    ``str(err)`` reads ``joints.csv: row 5: field 'q3': expected a number, got 'abc'``.
    """

    def __init__(self, file: str | os.PathLike, reason: str, *, row: int | None = None,
                 field: str | None = None) -> None:
        self.row = row
        super().__init__(str(file), reason, field=field)

    def _format(self) -> str:
        parts = [self.file]
        if self.row is not None:
            parts.append(f"row {self.row}")
        if self.field:
            parts.append(f"field '{self.field}'")
        parts.append(self.reason)
        return ": ".join(parts)

    def __reduce__(self):
        return (_rebuild_source_error, (self.file, self.reason, self.row, self.field))


def _rebuild_source_error(file, reason, row, field):
    return SourceError(file, reason, row=row, field=field)


# --------------------------------------------------------------------------- small helpers


def _name(path: str | os.PathLike) -> str:
    return os.fspath(path)


def _read_text(path: Path, what: str) -> str:
    if not path.exists():
        raise SourceError(path, f"no such {what} file")
    if not path.is_file():
        raise SourceError(path, f"not a regular file (expected the {what} file)")
    try:
        if path.stat().st_size > 256 * 2**20:
            raise SourceError(path, f"larger than 256 MiB; not a {what} file")
        return path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise SourceError(path, f"not UTF-8 text (bad byte at offset {e.start})") from None
    except OSError as e:
        raise SourceError(path, f"cannot be read ({e.strerror or e})") from None


def _load_structured(path: Path, what: str) -> Any:
    """A YAML or JSON file (by extension; YAML otherwise) as Python objects."""
    text = _read_text(path, what)
    if path.suffix.lower() == ".json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as e:
            raise SourceError(path, f"invalid JSON: {e.msg} (line {e.lineno}, column {e.colno})") from None
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise SourceError(path, f"invalid YAML: {problem}{where}") from None


def _number(x: Any, file, field: str, row: int | None = None) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, str)):
        raise SourceError(file, f"expected a number, got {type(x).__name__}", row=row, field=field)
    try:
        v = float(x)
    except (ValueError, OverflowError):
        raise SourceError(file, f"expected a number, got {x!r}", row=row, field=field) from None
    if not math.isfinite(v):
        raise SourceError(file, f"expected a finite number, got {x!r}", row=row, field=field)
    return v


def _numbers(x: Any, n: int | Sequence[int], file, field: str) -> np.ndarray:
    """A flat list of numbers of one of the lengths ``n``."""
    counts = (n,) if isinstance(n, int) else tuple(n)
    if isinstance(x, (list, tuple)) and x and all(isinstance(r, (list, tuple)) for r in x):
        x = [v for r in x for v in r]  # nested rows
    if not isinstance(x, (list, tuple)):
        raise SourceError(file, f"expected a list of {' or '.join(map(str, counts))} numbers, got "
                                f"{type(x).__name__}", field=field)
    if len(x) not in counts:
        raise SourceError(file, f"expected {' or '.join(map(str, counts))} numbers, got {len(x)}", field=field)
    return np.array([_number(v, file, f"{field}[{i}]") for i, v in enumerate(x)], dtype=float)


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _unit(value: Any, table: dict, file, field: str) -> float:
    if value not in table:
        raise SourceError(file, f"unknown unit {value!r}; expected one of {', '.join(table)}", field=field)
    return table[value]


# --------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class CameraIntrinsics:
    """A camera's intrinsics as read from a calibration file.

    Attributes
    ----------
    image_size : (int, int)
        ``(width, height)``, px.
    K : (3, 3) float64
        OpenCV camera matrix, px.
    dist : (k,) float64
        OpenCV distortion coefficients ``[k1, k2, p1, p2, k3, ...]``.
    source_format : str
        ``"opencv"``, ``"ros-camera_info"`` or ``"ros-calibration"``.
    """

    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    source_format: str


def _camera_matrix(K: np.ndarray, file, field: str) -> np.ndarray:
    K = K.reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1], atol=1e-9) and abs(K[1, 0]) <= 1e-9):
        raise SourceError(file, f"not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0: "
                                f"{K.tolist()}", field=field)
    return K


def _image_size(w: Any, h: Any, file, fw: str, fh: str) -> tuple[int, int]:
    out = []
    for v, f in ((w, fw), (h, fh)):
        x = _number(v, file, f)
        if x != int(x) or x < 1:
            raise SourceError(file, f"expected a positive whole number of pixels, got {v!r}", field=f)
        out.append(int(x))
    return out[0], out[1]


def read_camera(path: str | os.PathLike) -> CameraIntrinsics:
    """Read camera intrinsics from an OpenCV ``FileStorage`` or a ROS camera YAML file.

    Parameters
    ----------
    path : path-like
        * OpenCV ``FileStorage`` (``.xml``, or YAML starting ``%YAML:1.0``):
          ``camera_matrix`` (3x3), ``distortion_coefficients`` (4, 5, 8, 12 or
          14; optional), ``image_width``, ``image_height``;
        * ROS ``sensor_msgs/CameraInfo`` as YAML: ``width``, ``height``, ``K``
          (9, row-major), ``D``, ``distortion_model`` (``plumb_bob`` or
          ``rational_polynomial``; lower-case ``k``, ``d`` of ROS 2 too);
        * ROS ``camera_calibration`` file: ``image_width``, ``image_height``,
          ``camera_matrix: {rows, cols, data}``, ``distortion_model``,
          ``distortion_coefficients: {data}``.

    Returns
    -------
    CameraIntrinsics

    Raises
    ------
    SourceError
        Naming the file and field: missing key, wrong shape, an unknown
        distortion model, a malformed file.
    """
    p = Path(path)
    text = _read_text(p, "camera")
    head = text.lstrip()[:200]
    if p.suffix.lower() == ".xml" or head.startswith("%YAML:1.") or "!!opencv-matrix" in text:
        return _read_opencv_camera(p)
    doc = _load_structured(p, "camera")
    if not isinstance(doc, dict):
        raise SourceError(p, "expected a mapping of camera fields (OpenCV FileStorage or ROS camera_info YAML)")
    return _read_ros_camera(p, doc)


def _read_opencv_camera(p: Path) -> CameraIntrinsics:
    import cv2

    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_AUTO)
    except (cv2.error, SystemError) as e:  # a parse error reaches Python as SystemError wrapping cv2.error
        e = e.__cause__ or e.__context__ or e if isinstance(e, SystemError) else e
        msg = str(e).strip().splitlines()
        detail = next((ln.split("error:", 1)[-1].strip() for ln in msg if "error:" in ln), msg[-1] if msg else "")
        raise SourceError(p, f"not a readable OpenCV FileStorage file ({detail})") from None
    try:
        if not fs.isOpened():
            raise SourceError(p, "not a readable OpenCV FileStorage file")

        def node(*names):
            for n in names:
                nd = fs.getNode(n)
                if not nd.empty() and not nd.isNone():
                    return n, nd
            return names[0], None

        kname, kn = node("camera_matrix", "cameraMatrix", "K")
        if kn is None:
            raise SourceError(p, "required key is missing (the 3x3 camera matrix)", field="camera_matrix")
        K = kn.mat()
        if K is None or K.size != 9:
            raise SourceError(p, "expected a 3x3 opencv-matrix", field=kname)
        K = _camera_matrix(np.asarray(K, float), p, kname)
        if not np.all(np.isfinite(K)):
            raise SourceError(p, "contains NaN or infinity", field=kname)
        dname, dn = node("distortion_coefficients", "distCoeffs", "dist_coeffs", "D")
        if dn is None:
            dist = np.zeros(5)
        else:
            d = dn.mat()
            if d is None:
                raise SourceError(p, "expected an opencv-matrix of coefficients", field=dname)
            dist = np.asarray(d, float).ravel()
            if dist.size not in DIST_COUNTS:
                raise SourceError(p, f"expected 4, 5, 8, 12 or 14 coefficients, got {dist.size}", field=dname)
            if not np.all(np.isfinite(dist)):
                raise SourceError(p, "contains NaN or infinity", field=dname)
        size = []
        for key in ("image_width", "image_height"):
            nd = fs.getNode(key)
            if nd.empty() or nd.isNone():
                raise SourceError(p, "required key is missing (the calibrated image size, px)", field=key)
            if not nd.isReal() and not nd.isInt():
                raise SourceError(p, "expected a number of pixels", field=key)
            size.append(nd.real())
        cam = CameraIntrinsics(_image_size(size[0], size[1], p, "image_width", "image_height"), K, dist, "opencv")
    finally:
        fs.release()
    return _plausible(p, cam, kname, dname)


def _plausible(p: Path, cam: CameraIntrinsics, kfield: str, dfield: str) -> CameraIntrinsics:
    """The plausibility bounds of ``basecal run`` (pipeline.io.limits), naming the source file."""
    for problem, fld in ((limits.image_size_problem(*cam.image_size), "image size"),
                         (limits.intrinsics_problem(cam.K, cam.image_size), kfield),
                         (limits.distortion_problem(cam.K, cam.dist, cam.image_size), dfield)):
        if problem is not None:
            raise SourceError(p, problem, field=fld)
    return cam


def _read_ros_camera(p: Path, doc: dict) -> CameraIntrinsics:
    def get(*names, required=True):
        for n in names:
            if n in doc and doc[n] is not None:
                return n, doc[n]
        if required:
            raise SourceError(p, "required key is missing", field=names[0])
        return names[0], None

    if isinstance(doc.get("camera_matrix"), dict):  # camera_calibration's file form
        kind = "ros-calibration"
        kname, kv = "camera_matrix.data", doc["camera_matrix"].get("data")
        if kv is None:
            raise SourceError(p, "required key is missing", field="camera_matrix.data")
        wname, w = get("image_width")
        hname, h = get("image_height")
        dd = doc.get("distortion_coefficients")
        dname, dv = "distortion_coefficients.data", (dd.get("data") if isinstance(dd, dict) else dd)
    else:
        kind = "ros-camera_info"
        kname, kv = get("K", "k")
        wname, w = get("width")
        hname, h = get("height")
        dname, dv = get("D", "d", required=False)
    K = _camera_matrix(_numbers(kv, 9, p, kname), p, kname)
    mname, model = get("distortion_model", required=False)
    coeffs = np.zeros(0) if dv is None else _numbers(dv, range(0, 15), p, dname)
    if model is None:
        if coeffs.size not in (0, *DIST_COUNTS):
            raise SourceError(p, f"expected 4, 5, 8, 12 or 14 coefficients, got {coeffs.size}", field=dname)
    else:
        if model not in ROS_DISTORTION_MODELS:
            raise SourceError(p, f"unknown distortion model {model!r}; basecal reads "
                                 f"{', '.join(ROS_DISTORTION_MODELS)} (OpenCV's model); 'equidistant' (fisheye) is "
                                 "not supported", field=mname)
        n = ROS_DISTORTION_MODELS[model]
        if coeffs.size not in (0, n):
            raise SourceError(p, f"distortion model {model!r} has {n} coefficients, got {coeffs.size}", field=dname)
    dist = coeffs if coeffs.size else np.zeros(5)
    return _plausible(p, CameraIntrinsics(_image_size(w, h, p, wname, hname), K, dist, kind), kname, dname)


# --------------------------------------------------------------------------- transforms


def rpy_to_R(rpy: np.ndarray) -> np.ndarray:
    """Rotation of ROS roll-pitch-yaw: fixed axes X, Y, Z, ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

    Parameters
    ----------
    rpy : (3,) float, rad
        ``[roll, pitch, yaw]`` (URDF ``<origin rpy>``, REP 103).

    Returns
    -------
    (3, 3) float
    """
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", np.asarray(rpy, float)).as_matrix()  # lower case: extrinsic axes


def _vec3(x: Any, file, field: str) -> np.ndarray:
    if isinstance(x, dict):
        missing = [k for k in ("x", "y", "z") if k not in x]
        if missing:
            raise SourceError(file, f"required key {missing[0]!r} is missing", field=f"{field}.{missing[0]}")
        return np.array([_number(x[k], file, f"{field}.{k}") for k in ("x", "y", "z")])
    return _numbers(x, 3, file, field)


def _quaternion_xyzw(x: Any, file, field: str, order: str) -> np.ndarray:
    if isinstance(x, dict):
        missing = [k for k in ("x", "y", "z", "w") if k not in x]
        if missing:
            raise SourceError(file, f"required key {missing[0]!r} is missing", field=f"{field}.{missing[0]}")
        q = np.array([_number(x[k], file, f"{field}.{k}") for k in ("x", "y", "z", "w")])
    else:
        q = _numbers(x, 4, file, field)
        if order == "wxyz":
            q = q[[1, 2, 3, 0]]
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-6:
        raise SourceError(file, f"not a unit quaternion (norm {n:.9g}); expected norm 1 within 1e-6", field=field)
    return q / n


def read_transform(path: str | os.PathLike, *, unit: str | None = None, key: str | None = None) -> np.ndarray:
    """Read a rigid transform (e.g. ``T_base_camera``) from a YAML or JSON file.

    Accepted forms (optionally under a top-level key such as ``T_base_camera``
    or ``transform``, as ``tf2_echo`` and ``TransformStamped`` YAML write it):

    * ``matrix: [[...] x 4]`` (or the 4x4 list itself);
    * ``translation: {x, y, z}`` + ``rotation: {x, y, z, w}`` (ROS order);
      lists also: ``translation: [x, y, z]``, ``quaternion_xyzw``,
      ``quaternion_wxyz``, or ``quaternion`` / ``rotation`` (ROS order x y z w);
    * ``xyz: [x, y, z]`` + ``rpy: [roll, pitch, yaw]`` (rad; ``rpy_deg`` in
      degrees): ROS fixed axes, ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

    Lengths are metres (ROS, REP 103) unless the file says ``unit: mm`` or
    ``unit`` is given.

    Parameters
    ----------
    path : path-like
    unit : {"m", "mm"}, optional
        Unit of the file's lengths when the file does not say (default "m").
    key : str, optional
        A top-level key to read the transform from.

    Returns
    -------
    T : (4, 4) float64, mm
        Rigid.

    Raises
    ------
    SourceError
        Naming the file and the field.
    """
    p = Path(path)
    doc = _load_structured(p, "transform")
    prefix = ""
    units = []  # the innermost statement of the unit wins
    for _ in range(3):  # T_base_camera: / transform: / TransformStamped's transform:
        if not isinstance(doc, dict):
            break
        units += [doc[u] for u in ("unit", "units") if u in doc]
        k = next((k for k in ([key] if key else []) + ["T_base_camera", "transform"]
                  if isinstance(doc.get(k), (dict, list))), None)
        if k is None:
            break
        doc, prefix = doc[k], f"{prefix}{k}."
    if isinstance(doc, list):
        doc = {"matrix": doc}
    if not isinstance(doc, dict):
        raise SourceError(p, "expected a transform: matrix, translation + rotation, or xyz + rpy")
    u = units[-1] if units else (unit or "m")
    scale = _unit(u, _UNITS_MM, p, "unit")
    if "matrix" in doc or "T" in doc:
        mk = "matrix" if "matrix" in doc else "T"
        M = _numbers(doc[mk], 16, p, prefix + mk).reshape(4, 4)
        if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-9):
            raise SourceError(p, f"the last row of a homogeneous transform is [0, 0, 0, 1], got {M[3].tolist()}",
                              field=prefix + mk)
        R, t, rfield = M[:3, :3], M[:3, 3], prefix + mk
    else:
        tk = next((k for k in ("translation", "xyz", "position") if k in doc), None)
        if tk is None:
            raise SourceError(p, "required key is missing (or give 'matrix')", field=prefix + "translation")
        t = _vec3(doc[tk], p, prefix + tk)
        if "rpy" in doc or "rpy_deg" in doc:
            rk = "rpy" if "rpy" in doc else "rpy_deg"
            rpy = _numbers(doc[rk], 3, p, prefix + rk) * (math.pi / 180.0 if rk == "rpy_deg" else 1.0)
            R, rfield = rpy_to_R(rpy), prefix + rk
        else:
            for rk, order in (("rotation", "xyzw"), ("quaternion_xyzw", "xyzw"), ("quaternion_wxyz", "wxyz"),
                              ("quaternion", "xyzw"), ("orientation", "xyzw")):
                if rk in doc:
                    break
            else:
                raise SourceError(p, "required key is missing: a rotation as quaternion or rpy",
                                  field=prefix + "rotation")
            q = _quaternion_xyzw(doc[rk], p, prefix + rk, order)
            R, rfield = quat_to_R(q[[3, 0, 1, 2]]), prefix + rk
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, float) * scale
    try:
        T = check_rigid(T, name=rfield)
    except ValueError as e:
        raise SourceError(p, f"not a rigid transform ({e})", field=rfield) from None
    problem = limits.translation_problem(T[:3, 3])
    if problem is not None:
        raise SourceError(p, f"{problem}; read in {u} (say 'unit: mm' in the file, or --pose-unit, if that is wrong)",
                          field=prefix + tk if "matrix" not in doc and "T" not in doc else rfield)
    return T


# --------------------------------------------------------------------------- joints


@dataclass(frozen=True)
class JointRow:
    """One joint reading of a log.

    Attributes
    ----------
    row : int
        Line (CSV, counting the header) or line number (JSON lines), from 1.
    q : (n,) float64 or None
        Readings, rad (mm for prismatic joints); None: the row has none (empty cells).
    image, session : str or None
    index : int or None
    time : float or None
        s.
    """

    row: int
    q: np.ndarray | None
    image: str | None = None
    session: str | None = None
    index: int | None = None
    time: float | None = None


@dataclass(frozen=True)
class JointTable:
    """A log of joint readings.

    Attributes
    ----------
    file : str
    rows : tuple of JointRow
    joint_names : tuple of str or None
        The joint columns' names (None: positional).
    """

    file: str
    rows: tuple[JointRow, ...]
    joint_names: tuple[str, ...] | None = None

    @property
    def has(self) -> dict:
        """Which keys every row carries: ``{"image": bool, "session": bool, "index": bool, "time": bool}``."""
        return {k: bool(self.rows) and all(getattr(r, k) is not None for r in self.rows)
                for k in ("image", "session", "index", "time")}


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def read_joints(path: str | os.PathLike, *, n_joints: int | None = None, joint_names: Sequence[str] | None = None,
                unit: str = "rad", session: str | None = None, bounds: np.ndarray | None = None) -> JointTable:
    """Read a log of joint readings: CSV or JSON lines (``.jsonl`` / ``.ndjson``).

    CSV: a header row (any cell not a number) names the columns; columns
    ``image`` (or ``file``, ``filename``, ``path``), ``session``, ``index``
    (or ``frame``, ``seq``), ``time`` (or ``timestamp``, ``stamp``, ``t``,
    ``time_s``; seconds) have those meanings, the others are joints: those
    named in ``joint_names`` when all are present (in that order), else every
    remaining column in order. Without a header every column is a joint.
    A row whose joint cells are all empty has no reading. Lines starting with
    ``#`` are comments.

    JSON lines: one object a line with ``joints`` (or ``q``, or ``position``
    with ``name``, as ``sensor_msgs/JointState``; reordered by
    ``joint_names``), and optionally ``image``, ``session``, ``index``,
    ``time`` (or ``stamp``: seconds, or ``{sec(s), nanosec / nsecs}``).

    Parameters
    ----------
    path : path-like
    n_joints : int, optional
        Expected joint count (from the robot).
    joint_names : sequence of str, optional
        The robot's joint names, in order (from the URDF).
    unit : {"rad", "deg"}
        Unit of the readings of revolute joints (converted to rad).
    session : {"planned", "actual"}, optional
        The session of every row (a joints file a session).
    bounds : (n, 2) float, optional
        Accepted range of each reading (``pipeline.io.limits.joint_bounds``
        of the robot); a reading beyond it is refused naming its row.

    Returns
    -------
    JointTable

    Raises
    ------
    SourceError
        Naming the file, the row and the field (column).
    """
    p = Path(path)
    scale = _unit(unit, _ANGLE_UNITS, p, "--joint-unit")
    if session is not None and session not in SESSIONS:
        raise ValueError(f"session must be one of {SESSIONS}, got {session!r}")
    text = _read_text(p, "joints")
    if p.suffix.lower() in (".jsonl", ".ndjson", ".json"):
        table = _joints_jsonl(p, text, n_joints, joint_names)
    else:
        table = _joints_csv(p, text, n_joints, joint_names)
    if not table.rows:
        raise SourceError(p, "no joint readings (the file holds no data rows)")
    rows = []
    for r in table.rows:
        if r.session is not None and r.session not in SESSIONS:
            raise SourceError(p, f"unknown session {r.session!r}; expected 'planned' or 'actual'", row=r.row,
                              field="session")
        q = None if r.q is None else r.q * scale
        if q is not None and bounds is not None and len(q) == len(bounds):
            out = limits.joint_problem(q, bounds, "the robot's limits; 2 pi rad where none are stated")
            if out is not None:
                j, why = out
                name = table.joint_names[j] if table.joint_names else f"joint {j + 1}"
                raise SourceError(p, why + (" (or pass --joint-unit deg)" if unit == "rad" and "degrees?" in why else ""),
                                  row=r.row, field=name)
        rows.append(JointRow(r.row, q, r.image, session or r.session, r.index, r.time))
    return JointTable(table.file, tuple(rows), table.joint_names)


def _check_count(p, n: int, n_joints: int | None, row: int, field: str, names=None) -> None:
    if n_joints is not None and n != n_joints:
        named = f" ({', '.join(names)})" if names else ""
        raise SourceError(p, f"expected {n_joints} joint values (the robot's joints{named}), got {n}", row=row,
                          field=field)


def _joints_csv(p: Path, text: str, n_joints, joint_names) -> JointTable:
    lines = [(k + 1, row) for k, row in enumerate(csv.reader(io.StringIO(text)))
             if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
    if not lines:
        return JointTable(str(p), ())
    first_no, first = lines[0]
    header = None
    if any(c.strip() and not _is_float(c.strip()) for c in first):
        header = [c.strip() for c in first]
        lines = lines[1:]
    special: dict[str, int] = {}
    if header is None:
        joint_cols = list(range(len(first)))
        names = None
        _check_count(p, len(joint_cols), n_joints, first_no, "columns")
    else:
        low = [h.lower() for h in header]
        if len(set(low)) != len(low):
            dup = next(h for h in low if low.count(h) > 1)
            raise SourceError(p, f"column {dup!r} appears twice", row=first_no, field="header")
        for key, cands in (("image", _IMAGE_COLS), ("session", _SESSION_COLS), ("index", _INDEX_COLS),
                           ("time", _TIME_COLS), ("point", _POINT_COLS)):
            for c in cands:
                if c in low:
                    special[key] = low.index(c)
                    break
        rest = [i for i in range(len(header)) if i not in special.values()]
        if joint_names and all(n in header for n in joint_names):
            joint_cols = [header.index(n) for n in joint_names]
            ignored = [header[i] for i in rest if i not in joint_cols]
            if ignored:
                raise SourceError(p, f"column(s) {', '.join(map(repr, ignored))} are neither joints of the robot "
                                     f"({', '.join(joint_names)}) nor image, session, index or time",
                                  row=first_no, field="header")
        else:
            joint_cols = rest
        names = [header[i] for i in joint_cols]
        _check_count(p, len(joint_cols), n_joints, first_no, "header", names)
        if not joint_cols:
            raise SourceError(p, "no joint columns", row=first_no, field="header")
    width = len(header) if header is not None else len(first)
    rows = []
    for no, row in lines:
        if len(row) != width:
            raise SourceError(p, f"expected {width} cells (as the {'header' if header else 'first row'}), "
                                 f"got {len(row)}", row=no)
        cells = [row[i].strip() for i in joint_cols]
        label = (lambda i: names[i]) if names else (lambda i: f"column {joint_cols[i] + 1}")
        if all(c == "" for c in cells):
            q = None
        else:
            q = np.array([_number(c, p, label(i), no) if c != "" else _empty(p, no, label(i))
                          for i, c in enumerate(cells)])
        extra: dict[str, Any] = {}
        for key, i in special.items():
            v = row[i].strip()
            if v == "":
                continue
            if key in ("index", "point"):
                x = _number(v, p, header[i], no)
                if x != int(x) or x < 0:
                    raise SourceError(p, f"expected a whole number >= 0, got {v!r}", row=no, field=header[i])
                extra[key] = int(x)
            elif key == "time":
                extra[key] = _number(v, p, header[i], no)
            else:
                extra[key] = v
        extra.pop("point", None)
        rows.append(JointRow(no, q, **extra))
    return JointTable(str(p), tuple(rows), tuple(names) if names else None)


def _empty(p, no, label):
    raise SourceError(p, "empty cell (a row has all its joints, or none)", row=no, field=label)


def _stamp(v: Any, p, no, field: str) -> float:
    if isinstance(v, dict):
        s = v.get("secs", v.get("sec"))
        ns = v.get("nsecs", v.get("nanosec", 0))
        if s is None:
            raise SourceError(p, "expected seconds, or {sec, nanosec}", row=no, field=field)
        return _number(s, p, f"{field}.sec", no) + 1e-9 * _number(ns, p, f"{field}.nanosec", no)
    return _number(v, p, field, no)


def _joints_jsonl(p: Path, text: str, n_joints, joint_names) -> JointTable:
    rows = []
    names_seen = None
    for no, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            raise SourceError(p, f"invalid JSON: {e.msg} (column {e.colno})", row=no) from None
        if not isinstance(obj, dict):
            raise SourceError(p, f"expected a JSON object, got {type(obj).__name__}", row=no)
        key = next((k for k in ("joints", "q", "position") if k in obj), None)
        if key is None:
            raise SourceError(p, "required key is missing (the readings: 'joints', 'q' or 'position')", row=no,
                              field="joints")
        vals = obj[key]
        if vals is None:
            q = None
        else:
            if not isinstance(vals, list):
                raise SourceError(p, f"expected a list of numbers, got {type(vals).__name__}", row=no, field=key)
            q = np.array([_number(v, p, f"{key}[{i}]", no) for i, v in enumerate(vals)])
            nm = obj.get("name")
            if nm is not None:
                if not (isinstance(nm, list) and len(nm) == len(vals) and all(isinstance(s, str) for s in nm)):
                    raise SourceError(p, f"expected {len(vals)} joint names, one a value of {key!r}", row=no,
                                      field="name")
                if joint_names:
                    missing = [n for n in joint_names if n not in nm]
                    if missing:
                        raise SourceError(p, f"joint {missing[0]!r} of the robot has no reading", row=no,
                                          field="name")
                    q = np.array([q[nm.index(n)] for n in joint_names])
                names_seen = tuple(joint_names or nm)
            _check_count(p, len(q), n_joints, no, key)
        extra: dict[str, Any] = {}
        for k, cands in (("image", _IMAGE_COLS), ("session", _SESSION_COLS), ("index", _INDEX_COLS)):
            c = next((c for c in cands if obj.get(c) is not None), None)
            if c is None:
                continue
            v = obj[c]
            if k == "index":
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise SourceError(p, f"expected a whole number >= 0, got {v!r}", row=no, field=c)
            elif not isinstance(v, str):
                raise SourceError(p, f"expected a string, got {type(v).__name__}", row=no, field=c)
            extra[k] = v
        tk = next((c for c in _TIME_COLS if obj.get(c) is not None), None)
        if tk is None and isinstance(obj.get("header"), dict) and obj["header"].get("stamp") is not None:
            extra["time"] = _stamp(obj["header"]["stamp"], p, no, "header.stamp")
        elif tk is not None:
            extra["time"] = _stamp(obj[tk], p, no, tk)
        rows.append(JointRow(no, q, **extra))
    return JointTable(str(p), tuple(rows), names_seen)


# --------------------------------------------------------------------------- robot


def read_dh(path: str | os.PathLike) -> list[dict]:
    """Read a standard DH table: CSV (header ``a, alpha, d, offset``) or YAML.

    One row a joint, ``T = Rz(q + offset) Tz(d) Tx(a) Rx(alpha)``. Columns (or
    keys) may carry a unit: ``a_mm`` / ``a_m``, ``d_mm`` / ``d_m``,
    ``alpha_deg``, ``offset_deg`` (plain ``a``, ``d``: mm; ``alpha``,
    ``offset``: rad); ``offset`` is optional (0); ``name`` labels the joint.
    YAML: a list of rows, or ``{dh: [rows]}``.

    Returns
    -------
    list of dict
        ``{"a", "alpha", "d", "offset"[, "name"]}`` in mm and rad: the
        manifest's ``robot.dh``.

    Raises
    ------
    SourceError
    """
    p = Path(path)
    if p.suffix.lower() == ".csv":
        text = _read_text(p, "DH table")
        data = [(k + 1, r) for k, r in enumerate(csv.reader(io.StringIO(text)))
                if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
        if not data:
            raise SourceError(p, "no DH rows")
        header = [c.strip().lower() for c in data[0][1]]
        raw = []
        for no, r in data[1:]:
            if len(r) != len(header):
                raise SourceError(p, f"expected {len(header)} cells (as the header), got {len(r)}", row=no)
            raw.append((no, {h: c.strip() for h, c in zip(header, r) if c.strip() != ""}))
    else:
        doc = _load_structured(p, "DH table")
        if isinstance(doc, dict) and "dh" in doc:
            doc = doc["dh"]
        if not isinstance(doc, list):
            raise SourceError(p, "expected a list of DH rows (or {dh: [rows]})")
        raw = []
        for k, r in enumerate(doc):
            if not isinstance(r, dict):
                raise SourceError(p, f"expected a mapping of a, alpha, d, offset, got {type(r).__name__}", row=k + 1)
            raw.append((k + 1, {str(a).lower(): b for a, b in r.items()}))
    if not raw:
        raise SourceError(p, "no DH rows")
    length = {"": 1.0, "_mm": 1.0, "_m": 1000.0}
    angle = {"": 1.0, "_rad": 1.0, "_deg": math.pi / 180.0}
    rows = []
    for no, r in raw:
        out: dict[str, Any] = {}
        used = set()
        for key, units, required in (("a", length, True), ("alpha", angle, True), ("d", length, True),
                                     ("offset", angle, False)):
            found = [(key + s, f) for s, f in units.items() if key + s in r]
            if key == "offset" and not found:
                found = [(k, angle[s]) for k in ("theta", "theta_rad", "theta_deg") if k in r
                         for s in ("_deg" if k.endswith("deg") else "",)]
            if len(found) > 1:
                raise SourceError(p, f"{key!r} is given twice ({', '.join(k for k, _ in found)})", row=no, field=key)
            if not found:
                if required:
                    raise SourceError(p, "required column is missing", row=no, field=key)
                out[key] = 0.0
                continue
            k, f = found[0]
            used.add(k)
            out[key] = _number(r[k], p, k, no) * f
        if "name" in r:
            used.add("name")
            out["name"] = str(r["name"])
        unknown = [k for k in r if k not in used]
        if unknown:
            raise SourceError(p, f"unknown column {unknown[0]!r} (accepted: a, alpha, d, offset with optional "
                                 "unit suffixes _mm, _m, _rad, _deg, and name)", row=no, field=unknown[0])
        rows.append(out)
    return rows


def _urdf_fixed_pose(p: Path, root: ET.Element, link: str) -> tuple[str, np.ndarray]:
    """``(root link, T_root_link in mm)`` composing the fixed joints above ``link``."""
    parent_of = {}
    for j in root.findall("joint"):
        c, pa = j.find("child"), j.find("parent")
        if c is not None and pa is not None:
            parent_of[c.get("link")] = j
    T = np.eye(4)
    seen = {link}
    while link in parent_of:
        j = parent_of[link]
        if j.get("type") != "fixed":
            raise SourceError(p, f"joint {j.get('name')!r} between the URDF's root and the base link moves "
                                 f"(type {j.get('type')!r}); the base must be fixed to the root", field="--base")
        o = j.find("origin")
        Tj = np.eye(4)
        if o is not None:
            xyz = [float(v) for v in (o.get("xyz") or "0 0 0").split()]
            rpy = [float(v) for v in (o.get("rpy") or "0 0 0").split()]
            Tj[:3, :3], Tj[:3, 3] = rpy_to_R(rpy), np.array(xyz) * 1000.0
        T = Tj @ T
        link = j.find("parent").get("link")
        if link in seen:
            raise SourceError(p, "the joints above the base link form a cycle", field="--base")
        seen.add(link)
    return link, T


def urdf_robot(path: str | os.PathLike, tip: str, base: str | None = None):
    """The chain of a URDF from ``base`` to ``tip``, as a dataset can describe it.

    Parameters
    ----------
    path : path-like
        The URDF file (lengths in metres).
    tip : str
        The link at the target centre (or the flange, with ``T_flange_tool``).
    base : str, optional
        The robot's base link (the frame the camera is fixed in); default the
        URDF's root link. Only fixed joints may lie between the root and it.

    Returns
    -------
    robot : pipeline.robot.urdf.URDFRobot
        The chain from the root link to ``tip``.
    T_base_link0 : (4, 4) float, mm
        Pose of the URDF's root link in the ``base`` link's frame (the
        manifest's ``robot.T_base_link0``).

    Raises
    ------
    SourceError
        Naming the URDF file and the field (``robot.tip``, ``--base``, ...).
    """
    from pipeline.robot.urdf import URDFError, load_urdf_robot

    p = Path(path)
    try:
        robot = load_urdf_robot(p, tip)
    except URDFError as e:
        field_ = {"robot.tip": "--tip"}.get(e.field, e.field)
        raise SourceError(p, e.reason, field=field_) from None
    T_base_link0 = np.eye(4)
    if base is not None and base != robot.root:
        if base not in robot.links:
            xml_root = ET.parse(p).getroot()
            if base not in {el.get("name") for el in xml_root.iter("link")}:
                raise SourceError(p, f"{base!r} is not a link of the URDF", field="--base")
            raise SourceError(p, f"{base!r} is not on the chain from the root {robot.root!r} to {tip!r}",
                              field="--base")
        _, T_root_base = _urdf_fixed_pose(p, ET.parse(p).getroot(), base)  # refuses a moving joint on the way
        T_base_link0 = invert_T(T_root_base)
    return robot, T_base_link0


# --------------------------------------------------------------------------- images


@dataclass(frozen=True)
class ImageRef:
    """One image to import.

    Attributes
    ----------
    session : {"planned", "actual"}
    point : int
    source : Path
        The file to copy or link.
    rel : str
        Its path in the new dataset folder.
    keys : tuple of str
        Names a joint log may give it by (its path relative to its folder, with
        and without the folder name, and its file name).
    time : float or None
        s.
    """

    session: str
    point: int
    source: Path
    rel: str
    keys: tuple[str, ...]
    time: float | None = None


def _list_images(folder: Path, flag: str) -> tuple[list[Path], list[str]]:
    if not folder.exists():
        raise SourceError(folder, "no such folder", field=flag)
    if not folder.is_dir():
        raise SourceError(folder, "not a folder of images", field=flag)
    images, ignored = [], []
    for q in sorted(folder.iterdir(), key=lambda x: _natural_key(x.name)):
        if q.is_file() and q.suffix.lower() in IMAGE_EXTENSIONS and not q.name.startswith("."):
            images.append(q)
        else:
            ignored.append(q.name)
    if not images:
        raise SourceError(folder, f"no images (files ending {', '.join(IMAGE_EXTENSIONS)})", field=flag)
    return images, ignored


def _stem_time(q: Path) -> float | None:
    stem = q.name[: -len(q.suffix)] if q.suffix else q.name
    try:
        v = float(stem)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def session_images(planned: str | os.PathLike, actual: str | os.PathLike) -> tuple[list[ImageRef], list[str]]:
    """The images of one folder a session, paired into grid points.

    Images are taken in natural file-name order. When both folders hold the
    same file names, a name is one grid point; otherwise the k-th image of
    each folder is point k, and the folders must hold as many images.

    Returns
    -------
    images : list of ImageRef
        Planned first; stored as ``planned/<name>`` and ``actual/<name>``.
    notes : list of str
        Ignored files and how the points were paired.
    """
    lists, notes = {}, []
    for session, folder, flag in (("planned", Path(planned), "--planned"), ("actual", Path(actual), "--actual")):
        imgs, ignored = _list_images(folder, flag)
        lists[session] = imgs
        if ignored:
            notes.append(f"{folder}: {len(ignored)} file(s) ignored (not images): {', '.join(ignored[:5])}"
                         + (" ..." if len(ignored) > 5 else ""))
    pn, an = [q.name for q in lists["planned"]], [q.name for q in lists["actual"]]
    if pn == an:
        notes.append(f"points paired by file name ({len(pn)} in both sessions)")
    elif len(pn) == len(an):
        notes.append(f"the sessions' file names differ: points paired by order ({len(pn)} images each)")
    else:
        raise SourceError(planned, f"{len(pn)} planned and {len(an)} actual images with different file names: "
                                   "they cannot be paired into grid points; name each pair alike (000.png in both "
                                   "folders) or give one folder with --table", field="--planned")
    out = []
    for session, folder in (("planned", Path(planned)), ("actual", Path(actual))):
        for k, q in enumerate(lists[session]):
            keys = (q.name, f"{folder.name}/{q.name}", f"{session}/{q.name}")
            out.append(ImageRef(session, k, q, f"{session}/{q.name}", keys, _stem_time(q)))
    return out, notes


def table_images(folder: str | os.PathLike, table: str | os.PathLike) -> tuple[list[ImageRef], list[str]]:
    """The images of one folder with a CSV table of ``image, session, point[, time]``.

    ``image`` is relative to ``folder``; stored as ``images/<image>``.

    Returns
    -------
    images : list of ImageRef
    notes : list of str
    """
    folder, tp = Path(folder), Path(table)
    if not folder.is_dir():
        raise SourceError(folder, "no such folder" if not folder.exists() else "not a folder", field="--images")
    text = _read_text(tp, "image table")
    data = [(k + 1, r) for k, r in enumerate(csv.reader(io.StringIO(text)))
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not data:
        raise SourceError(tp, "empty table (expected a header image, session, point[, time])")
    header = [c.strip().lower() for c in data[0][1]]
    col = {}
    for key, cands in (("image", _IMAGE_COLS), ("session", _SESSION_COLS), ("point", _POINT_COLS),
                       ("time", _TIME_COLS)):
        c = next((c for c in cands if c in header), None)
        if c is None and key != "time":
            raise SourceError(tp, "required column is missing", row=data[0][0], field=key)
        if c is not None:
            col[key] = header.index(c)
    unknown = [h for i, h in enumerate(header) if i not in col.values()]
    if unknown:
        raise SourceError(tp, f"unknown column {unknown[0]!r} (accepted: image, session, point, time)",
                          row=data[0][0], field=unknown[0])
    out, seen, used = [], {}, set()
    real = folder.resolve()
    for no, r in data[1:]:
        if len(r) != len(header):
            raise SourceError(tp, f"expected {len(header)} cells (as the header), got {len(r)}", row=no)
        rel = r[col["image"]].strip()
        if not rel:
            raise SourceError(tp, "empty image path", row=no, field="image")
        q = folder / rel
        try:
            q.resolve().relative_to(real)
        except ValueError:
            raise SourceError(tp, f"image {rel!r} lies outside {folder}", row=no, field="image") from None
        if not q.is_file():
            raise SourceError(tp, f"no such image {rel!r} in {folder}", row=no, field="image")
        if q.suffix.lower() not in IMAGE_EXTENSIONS:
            raise SourceError(tp, f"{rel!r} is not a PNG, TIFF or JPEG file name", row=no, field="image")
        session = r[col["session"]].strip()
        if session not in SESSIONS:
            raise SourceError(tp, f"unknown session {session!r}; expected 'planned' or 'actual'", row=no,
                              field="session")
        pv = _number(r[col["point"]].strip(), tp, "point", no)
        if pv != int(pv) or pv < 0:
            raise SourceError(tp, f"expected a whole number >= 0, got {r[col['point']]!r}", row=no, field="point")
        key = (session, int(pv))
        if key in seen:
            raise SourceError(tp, f"({session}, point {int(pv)}) is also row {seen[key]}", row=no, field="point")
        seen[key] = no
        norm = Path(rel).as_posix()
        if norm in used:
            raise SourceError(tp, f"image {rel!r} is listed twice", row=no, field="image")
        used.add(norm)
        t = None
        if "time" in col and r[col["time"]].strip():
            t = _number(r[col["time"]].strip(), tp, header[col["time"]], no)
        out.append(ImageRef(session, int(pv), q, f"images/{norm}", (norm, q.name), t))
    if not out:
        raise SourceError(tp, "no rows (expected one a image)")
    out.sort(key=lambda im: (SESSIONS.index(im.session), im.point))
    return out, [f"{len(out)} images from {tp.name}"]


# --------------------------------------------------------------------------- matching


def match_joints(images: list[ImageRef], tables: list[JointTable], *, how: str = "auto",
                 tolerance_s: float = DEFAULT_TIME_TOLERANCE_S) -> tuple[list[np.ndarray | None], str]:
    """Each image's joint reading.

    Parameters
    ----------
    images : list of ImageRef
    tables : list of JointTable
        One log for both sessions, or one a session (rows carry ``session``).
    how : {"auto", "name", "index", "time"}
        ``name``: a row's ``image`` names the image (its file name, or its path
        relative to its folder); ``index``: rows in order (a row's ``index``
        when given), within each session when rows carry one, else planned
        images first then actual, counts equal; ``time``: the nearest reading
        (same session when rows carry one) within ``tolerance_s``, the images'
        times from the table or from file names that are a number of seconds.
        ``auto``: name if every row has an image, else time if every row and
        image has a time, else index.
    tolerance_s : float, s

    Returns
    -------
    joints : list of (n,) float or None
        One per image (None: no reading for it).
    how : str
        The mode used.

    Raises
    ------
    SourceError
        Unmatched names, mismatched counts, timestamps beyond the tolerance.
    """
    if how not in MATCH_MODES:
        raise ValueError(f"how must be one of {MATCH_MODES}, got {how!r}")
    rows = [(t, r) for t in tables for r in t.rows]
    if how == "auto":
        if rows and all(r.image is not None for _, r in rows):
            how = "name"
        elif rows and all(r.time is not None for _, r in rows) and all(im.time is not None for im in images):
            how = "time"
        else:
            how = "index"
    out: list[np.ndarray | None] = [None] * len(images)
    if how == "name":
        by_key: dict[str, list[int]] = {}
        for k, im in enumerate(images):
            for key in dict.fromkeys(im.keys):
                by_key.setdefault(key, []).append(k)
        taken: dict[int, tuple[str, int]] = {}
        for t, r in rows:
            if r.image is None:
                raise SourceError(t.file, "no image name (every row needs one with --match name)", row=r.row,
                                  field="image")
            cand = [k for k in by_key.get(Path(r.image).as_posix(), []) if r.session in (None, images[k].session)]
            if not cand:
                raise SourceError(t.file, f"no imported image is called {r.image!r}", row=r.row, field="image")
            if len(cand) > 1:
                raise SourceError(t.file, f"{r.image!r} names {len(cand)} images (in both sessions); give a "
                                          "session column or the path with its folder", row=r.row, field="image")
            k = cand[0]
            if k in taken:
                raise SourceError(t.file, f"image {r.image!r} also has row {taken[k][1]}", row=r.row, field="image")
            taken[k] = (t.file, r.row)
            out[k] = r.q
        return out, how
    if how == "index":
        sessions_known = bool(rows) and all(r.session is not None for _, r in rows)
        groups = ([(s, [k for k, im in enumerate(images) if im.session == s], [(t, r) for t, r in rows if r.session == s])
                   for s in SESSIONS] if sessions_known else [("both sessions", list(range(len(images))), rows)])
        for label, ks, rs in groups:
            explicit = rs and all(r.index is not None for _, r in rs)
            if explicit:
                for t, r in rs:
                    if r.index >= len(ks):
                        raise SourceError(t.file, f"index {r.index} is beyond the {len(ks)} images of {label}",
                                          row=r.row, field="index")
                    if out[ks[r.index]] is not None:
                        raise SourceError(t.file, f"index {r.index} is given twice", row=r.row, field="index")
                    out[ks[r.index]] = r.q
                continue
            if len(rs) != len(ks):
                file = rs[0][0].file if rs else tables[0].file
                order = "" if sessions_known else " (planned images first, then actual, in file-name order)"
                raise SourceError(file, f"{len(rs)} joint readings for {len(ks)} images of {label}: with --match "
                                        f"index each image needs one row{order}", field="rows")
            for k, (_, r) in zip(ks, rs):
                out[k] = r.q
        return out, how
    # time
    if not rows or any(r.time is None for _, r in rows):
        t, r = next(((t, r) for t, r in rows if r.time is None), (tables[0], None))
        raise SourceError(t.file, "no time (every row needs one with --match time)",
                          row=None if r is None else r.row, field="time")
    for k, im in enumerate(images):
        if im.time is None:
            raise SourceError(im.source, "no timestamp: with --match time, name images by their time in seconds "
                                         "(1712345678.250.png) or give --table with a time column", field="time")
        cand = [(abs(r.time - im.time), t, r) for t, r in rows if r.session in (None, im.session)]
        if not cand:
            raise SourceError(im.source, f"no joint reading of the {im.session} session", field="time")
        dt, t, r = min(cand, key=lambda c: c[0])
        if not dt <= tolerance_s:
            raise SourceError(im.source, f"no joint reading within {tolerance_s:g} s of the image's time {im.time:.6f} s "
                                         f"(nearest: {t.file} row {r.row} at {r.time:.6f} s, {dt:.3g} s away); raise "
                                         "--time-tolerance or check the clocks", field="time")
        out[k] = r.q
    return out, how


# --------------------------------------------------------------------------- putting it together


@dataclass
class ImportReport:
    """What :func:`import_dataset` wrote.

    Attributes
    ----------
    path : Path
        The new dataset folder.
    n_frames, n_images, n_joints : int
        Frames, frames with an image, frames with joint readings.
    matched_by : str
        How joints were matched to images.
    notes : list of str
    manifest : dict
    """

    path: Path
    n_frames: int
    n_images: int
    n_joints: int
    matched_by: str
    notes: list[str] = field(default_factory=list)
    manifest: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"dataset": str(self.path), "frames": self.n_frames, "images": self.n_images,
                "joint_readings": self.n_joints, "matched_by": self.matched_by, "notes": list(self.notes)}


def import_dataset(
    out: str | os.PathLike,
    *,
    images: list[ImageRef],
    camera: CameraIntrinsics,
    T_base_camera: np.ndarray,
    target_shape: str,
    target_radius: float,
    joints: list[np.ndarray | None] | None = None,
    matched_by: str = "none",
    dh: list[dict] | None = None,
    urdf: str | os.PathLike | None = None,
    tip: str | None = None,
    T_base_link0: np.ndarray | None = None,
    T_flange_tool: np.ndarray | None = None,
    name: str | None = None,
    robot_name: str | None = None,
    noise: dict | None = None,
    link: bool = False,
    overwrite: bool = False,
    notes: list[str] | None = None,
    progress=None,
) -> ImportReport:
    """Write a dataset folder from imported pieces; validated first, written atomically.

    Parameters
    ----------
    out : path-like
        The new dataset folder.
    images : list of ImageRef
    camera : CameraIntrinsics
    T_base_camera : (4, 4) float, mm
    target_shape : {"sphere", "disc"}
    target_radius : float, mm
    joints : list of (n,) float or None, optional
        One per image, rad.
    matched_by : str
    dh : list of dict, optional
        DH rows (mm, rad); or
    urdf, tip : path-like, str, optional
        A URDF file (copied into ``robot/``) and its tip link.
    T_base_link0, T_flange_tool : (4, 4) float, mm, optional
    name, robot_name : str, optional
    noise : dict, optional
        ``pixel_std`` (px), ``joint_std`` (rad).
    link : bool
        Hard-link the images instead of copying them.
    overwrite : bool
    notes : list of str, optional
    progress : callable, optional
        Called with the number of files written so far.

    Returns
    -------
    ImportReport

    Raises
    ------
    pipeline.io.dataset.DatasetError
        What :func:`pipeline.io.writer.write_dataset` refuses (naming the
        image file, frame and field), nothing written.
    """
    if (dh is None) == (urdf is None):
        raise ValueError("give the robot as dh rows or as a urdf file, one of them")
    joints = joints if joints is not None else [None] * len(images)
    frames, sources = [], {}
    for im, q in zip(images, joints):
        fr: dict[str, Any] = {"session": im.session, "point": int(im.point), "image": im.rel}
        if q is not None:
            fr["joints"] = [float(v) for v in q]
        frames.append(fr)
        sources[im.rel] = im.source
    robot: dict[str, Any] = {}
    if robot_name:
        robot["name"] = robot_name
    if T_base_link0 is not None:
        robot["T_base_link0"] = np.asarray(T_base_link0, float).tolist()
    if dh is not None:
        robot["dh"] = dh
    else:
        rel = f"robot/{Path(urdf).name}"
        robot["urdf"], robot["tip"] = rel, tip
        sources[rel] = Path(urdf)
    if T_flange_tool is not None:
        robot["T_flange_tool"] = np.asarray(T_flange_tool, float).tolist()
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "name": name or Path(out).name,
        "camera": {
            "image_size": [int(v) for v in camera.image_size],
            "K": np.asarray(camera.K, float).tolist(),
            "dist": np.asarray(camera.dist, float).tolist(),
            "T_base_camera": np.asarray(T_base_camera, float).tolist(),
        },
        "target": {"shape": target_shape, "radius": float(target_radius)},
        "robot": robot,
    }
    nz = {k: v for k, v in (noise or {}).items() if v is not None}
    if nz:
        manifest["noise"] = nz
    manifest["frames"] = frames
    import warnings

    from pipeline.io.dataset import DatasetWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DatasetWarning)
        path = write_dataset(out, manifest, sources=sources, link=link, overwrite=overwrite, progress=progress)
    all_notes = list(notes or []) + [str(w.message) for w in caught if issubclass(w.category, DatasetWarning)]
    n_j = sum(1 for q in joints if q is not None)
    if n_j < len(images):
        all_notes.append(f"{len(images) - n_j} image(s) have no joint reading (camera only)")
    return ImportReport(path, len(frames), len(images), n_j, matched_by, all_notes, manifest)
