"""``result.json`` read back and written out in the formats robot stacks read.

:func:`load_result` reads and checks a ``result.json`` of ``basecal run``
(refusing malformed entries with their path, listing unknown keys).
:func:`export_result` writes its ``T_planned_actual`` (and, given the planned
base's pose in a world frame, the base's corrected pose ``T_world_actual``) as

* ``urdf``: a URDF holding the fixed joints with ``<origin xyz rpy>``
  (loadable as it is; the origins are the fragments to paste);
* ``tf``: a tf2 YAML (``tf2_msgs/TFMessage``: ``transforms`` of
  ``geometry_msgs/TransformStamped``) with the ``static_transform_publisher``
  arguments of each transform;
* ``yaml``: a plain YAML with the matrix, the quaternion, ROS roll-pitch-yaw
  and the 6x6 covariance in ROS order;
* ``csv``: one row a transform.

Conventions (``docs/your-rig.md``, "Exporting the result"):

* lengths in **metres** (ROS, REP 103) in every format; angles in rad;
* ``rpy`` is ROS's: fixed axes X, Y, Z, ``R = Rz(yaw) Ry(pitch) Rx(roll)``
  (the same as intrinsic Z-Y'-X'' yaw-pitch-roll); quaternions ``x, y, z, w``;
* covariance: 6x6 row-major, order ``x, y, z, roll, pitch, yaw`` (ROS
  ``PoseWithCovariance``): of the translation itself (m) and of a small
  rotation about the parent frame's fixed axes, ``R = exp([dtheta]x) R_hat``
  (rad). It is ``result.json``'s covariance of ``xi`` mapped by
  ``[[I, -[t]x], [0, I]]`` and scaled to metres.

Round trips (export, parse with a standard parser, rebuild the transform)
agree to 1e-12 (tests/test_export.py); roll-pitch-yaw loses precision within
about 1e-4 rad of pitch = ±pi/2 (the quaternion does not).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cameras.transforms import R_to_quat, adjoint, check_rigid, skew

__all__ = [
    "FORMATS",
    "RESULT_KEYS",
    "SENSOR_NAMES",
    "ResultError",
    "ResultDoc",
    "load_result",
    "R_to_rpy",
    "ros_covariance",
    "ExportedTransform",
    "transforms_of",
    "export_result",
    "to_urdf",
    "to_tf",
    "to_yaml",
    "to_csv",
]

#: Export formats.
FORMATS = ("urdf", "tf", "yaml", "csv")
#: Top-level keys of ``result.json`` version 1 (others are listed as warnings). Keep in step with
#: ``pipeline.io.result.result_to_json``.
RESULT_KEYS = ("format", "version", "dataset", "name", "source", "T_planned_actual", "translation_mm",
               "euler_zyx_rad", "quaternion_wxyz", "covariance", "covariance_parameterisation", "std",
               "sensors", "frames", "depth_model", "area_law", "noise", "online", "warnings", "timing_s",
               "trusted", "consistency", "model")
#: Keys of ``result.json``'s ``sensors``.
SENSOR_NAMES = ("camera", "encoders", "fused")
RESULT_FORMAT = "basecal-result"
#: Relative asymmetry and negative eigenvalue (relative to the largest) tolerated in a covariance.
_COV_TOL = 1e-9


class ResultError(ValueError):
    """A ``result.json`` is unreadable or malformed; the message names the file and the field."""


@dataclass
class ResultDoc:
    """A checked ``result.json``.

    Attributes
    ----------
    path : Path
        The file (absolute).
    doc : dict
        As parsed.
    T_planned_actual : (4, 4) float64, mm
        Of the entry chosen (the best one, or ``sensor``).
    covariance : (6, 6) float64
        Of ``xi = [rho (mm), omega (rad)]``, ``T = exp_se3(xi) T_hat``.
    source : str
        Which estimate (``fused``, ``encoders``, ``camera``).
    dataset : Path or None
        The dataset the result was estimated from, resolved: as written when
        absolute, else relative to the result file's folder (then to the
        current folder, for results written before paths were absolute);
        None when it cannot be found.
    dataset_text : str or None
        As written.
    warnings : list of str
        Unknown keys, by path.
    """

    path: Path
    doc: dict
    T_planned_actual: np.ndarray
    covariance: np.ndarray
    source: str
    dataset: Path | None
    dataset_text: str | None
    warnings: list = field(default_factory=list)


def _rigid(v: Any, file: str, path: str) -> np.ndarray:
    try:
        T = np.array(v, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ResultError(f"{file}: field '{path}': expected a 4x4 matrix (nested lists of numbers)") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ResultError(f"{file}: field '{path}': expected a finite 4x4 matrix, got shape {T.shape}")
    try:
        return check_rigid(T, name=path)
    except ValueError as e:
        raise ResultError(f"{file}: field '{path}': {e}") from None


def _covariance(v: Any, file: str, path: str) -> np.ndarray:
    try:
        C = np.array(v, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ResultError(f"{file}: field '{path}': expected a 6x6 matrix (nested lists of numbers)") from None
    if C.shape != (6, 6) or not np.all(np.isfinite(C)):
        raise ResultError(f"{file}: field '{path}': expected a finite 6x6 matrix, got shape {C.shape}")
    scale = max(float(np.abs(C).max()), 1e-300)
    if np.abs(C - C.T).max() > _COV_TOL * scale:
        raise ResultError(f"{file}: field '{path}': not symmetric")
    if np.linalg.eigvalsh(0.5 * (C + C.T)).min() < -_COV_TOL * scale:
        raise ResultError(f"{file}: field '{path}': not positive semi-definite")
    return C


def load_result(path: str | os.PathLike, sensor: str | None = None) -> ResultDoc:
    """Read and check a ``result.json`` of ``basecal run``.

    Parameters
    ----------
    path : path-like
        The file, or the folder holding it.
    sensor : {"fused", "encoders", "camera"}, optional
        Which estimate; default the file's top-level (best) one.

    Returns
    -------
    ResultDoc

    Raises
    ------
    ResultError
        One line naming the file and the field: not JSON, another format or
        version, a transform that is not rigid, a covariance that is not a
        symmetric positive semi-definite 6x6, a sensor entry that is not an
        object, an unknown or absent ``sensor``.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "result.json"
    file = str(p)
    if not p.is_file():
        raise ResultError(f"{file}: no such result file (run `basecal run DATASET` first)")
    try:
        if p.stat().st_size > 1 << 30:
            raise ResultError(f"{file}: larger than 1 GiB; not a result.json")
        doc = json.loads(p.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        if isinstance(exc, ResultError):
            raise
        raise ResultError(f"{file}: not a readable JSON file ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    if not isinstance(doc, dict):
        raise ResultError(f"{file}: expected a JSON object (a basecal result.json)")
    if doc.get("format", RESULT_FORMAT) != RESULT_FORMAT:
        raise ResultError(f"{file}: field 'format': {doc.get('format')!r} is not {RESULT_FORMAT!r}")
    if doc.get("version", 1) != 1:
        raise ResultError(f"{file}: field 'version': unsupported version {doc.get('version')!r}; this basecal reads 1")
    if "T_planned_actual" not in doc:
        raise ResultError(f"{file}: field 'T_planned_actual': missing: not a basecal result.json")
    warnings_ = [f"{file}: unknown key {k!r} ignored" for k in doc if k not in RESULT_KEYS]
    sensors = doc.get("sensors", {})
    if not isinstance(sensors, dict):
        raise ResultError(f"{file}: field 'sensors': expected an object of estimates, got {type(sensors).__name__}")
    for k, v in sensors.items():
        if k not in SENSOR_NAMES:
            raise ResultError(f"{file}: field 'sensors.{k}': unknown sensor; expected {', '.join(SENSOR_NAMES)}")
        if not isinstance(v, dict):
            raise ResultError(f"{file}: field 'sensors.{k}': expected an object (an estimate), got {type(v).__name__}")
        _rigid(v.get("T_planned_actual"), file, f"sensors.{k}.T_planned_actual")
    if sensor is None:
        entry, prefix = doc, ""
        source = doc.get("source")
    else:
        if sensor not in SENSOR_NAMES:
            raise ResultError(f"{file}: unknown sensor {sensor!r}; expected {', '.join(SENSOR_NAMES)}")
        if sensor not in sensors:
            raise ResultError(f"{file}: field 'sensors.{sensor}': no {sensor!r} estimate "
                              f"(has {', '.join(sorted(sensors)) or 'none'})")
        entry, prefix, source = sensors[sensor], f"sensors.{sensor}.", sensor
    T = _rigid(entry.get("T_planned_actual"), file, prefix + "T_planned_actual")
    if entry.get("covariance") is None:
        raise ResultError(f"{file}: field '{prefix}covariance': missing")
    C = _covariance(entry["covariance"], file, prefix + "covariance")
    ds_text = doc.get("dataset")
    if ds_text is not None and (not isinstance(ds_text, str) or not ds_text.strip()):
        raise ResultError(f"{file}: field 'dataset': expected the dataset folder's path, got {ds_text!r}")
    return ResultDoc(p.absolute(), doc, T, C, str(source or "unknown"), resolve_dataset(ds_text, p), ds_text,
                     warnings_)


def resolve_dataset(text: str | None, result_file: Path) -> Path | None:
    """The dataset folder a result names: absolute as written; relative to the result's
    folder, else (older results) to the current folder; None when neither holds a
    ``dataset.json``."""
    if not text:
        return None
    q = Path(text)
    cands = [q] if q.is_absolute() else [Path(result_file).absolute().parent / q, Path.cwd() / q]
    for c in cands:
        if (c / "dataset.json").is_file():
            return c.resolve()
    return None


# --------------------------------------------------------------------------- conversions


def R_to_rpy(R: np.ndarray) -> np.ndarray:
    """ROS roll-pitch-yaw of a rotation: ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

    Parameters
    ----------
    R : (3, 3) float

    Returns
    -------
    (3,) float, rad
        ``[roll, pitch, yaw]``, pitch in ``[-pi/2, pi/2]``; at pitch = ±pi/2
        exactly, yaw = 0.
    """
    R = np.asarray(R, float)
    cp = math.hypot(R[0, 0], R[1, 0])
    pitch = math.atan2(-R[2, 0], cp)
    if cp > 1e-10:
        return np.array([math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])])
    return np.array([math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0])


def ros_covariance(T: np.ndarray, cov_xi: np.ndarray) -> np.ndarray:
    """``result.json``'s covariance of ``xi`` as ROS's 6x6 in m and rad.

    Parameters
    ----------
    T : (4, 4) float, mm
        The estimate ``T_hat``.
    cov_xi : (6, 6) float
        Of ``xi = [rho (mm), omega (rad)]`` with ``T = exp_se3(xi) T_hat``.

    Returns
    -------
    (6, 6) float
        Order ``x, y, z`` (m) then rotations about the parent's fixed X, Y, Z
        axes (rad): ``J cov J^T`` with ``J = [[I, -[t]x], [0, I]]``, the
        translation rows and columns divided by 1000.
    """
    J = np.eye(6)
    J[:3, 3:] = -skew(np.asarray(T, float)[:3, 3])
    S = np.diag([1e-3, 1e-3, 1e-3, 1.0, 1.0, 1.0])
    C = S @ J @ np.asarray(cov_xi, float) @ J.T @ S
    return 0.5 * (C + C.T)


@dataclass(frozen=True)
class ExportedTransform:
    """One transform to export: ``T_parent_child`` (mm) and its ROS covariance (m, rad) or None."""

    parent: str
    child: str
    T: np.ndarray
    covariance_ros: np.ndarray | None
    note: str

    @property
    def xyz_m(self) -> np.ndarray:
        return self.T[:3, 3] / 1000.0

    @property
    def quaternion_xyzw(self) -> np.ndarray:
        return R_to_quat(self.T[:3, :3])[[1, 2, 3, 0]]

    @property
    def rpy(self) -> np.ndarray:
        return R_to_rpy(self.T[:3, :3])


def transforms_of(result: ResultDoc, *, parent: str = "planned_base", child: str = "actual_base",
                  T_world_planned: np.ndarray | None = None, world: str = "world") -> list[ExportedTransform]:
    """The transforms an export holds.

    Parameters
    ----------
    result : ResultDoc
    parent, child : str
        Frame names of the planned and the actual base.
    T_world_planned : (4, 4) float, mm, optional
        The planned base's pose in ``world``: then the corrected base pose
        ``T_world_actual = T_world_planned @ T_planned_actual`` is exported
        too (its covariance through the adjoint of ``T_world_planned``, which
        is taken as exact), and ``world -> parent`` itself.

    Returns
    -------
    list of ExportedTransform
        ``parent -> child`` first; with ``T_world_planned`` also
        ``world -> parent`` and ``world -> child`` (corrected).
    """
    T, C = result.T_planned_actual, result.covariance
    out = [ExportedTransform(parent, child, T, ros_covariance(T, C),
                             f"T_planned_actual ({result.source} estimate): the actual base in the planned base's frame")]
    if T_world_planned is not None:
        Twp = np.asarray(T_world_planned, float)
        Twa = Twp @ T
        Ad = adjoint(Twp)
        out.append(ExportedTransform(world, parent, Twp, None, "T_world_planned as given (the planned base's pose)"))
        out.append(ExportedTransform(world, child, Twa, ros_covariance(Twa, Ad @ C @ Ad.T),
                                     "T_world_actual = T_world_planned @ T_planned_actual: the base's corrected pose"))
    return out


def _f(x: float) -> str:
    return repr(float(x))


def _header(result: ResultDoc) -> list[str]:
    return [f"basecal export of {result.path} ({result.source} estimate)",
            "lengths in metres; rpy: ROS fixed axes X, Y, Z, R = Rz(yaw) Ry(pitch) Rx(roll); "
            "quaternion x y z w",
            "covariance: 6x6 row-major, order x y z roll pitch yaw (m, rad; rotations about the parent's fixed axes)"]


def to_urdf(result: ResultDoc, transforms: list[ExportedTransform]) -> str:
    """A URDF with one fixed joint a transform of the tree (loadable with yourdfpy).

    The corrected base pose ``world -> child`` (when exported) is not a joint
    of the tree (``child`` already has the parent ``parent``); its origin is
    given in a comment, ready to paste into the robot's own URDF.
    """
    tree = [t for t in transforms if not (t.parent != transforms[0].parent and t.child == transforms[0].child)]
    links = list(dict.fromkeys([x for t in tree for x in (t.parent, t.child)]))
    lines = ['<?xml version="1.0"?>', "<!--"] + [f"  {h}" for h in _header(result)] + ["-->"]
    for t in transforms:
        if t not in tree:
            xyz, rpy = " ".join(map(_f, t.xyz_m)), " ".join(map(_f, t.rpy))
            lines += [f"<!-- {t.note}:", f'     {t.parent} -> {t.child}: <origin xyz="{xyz}" rpy="{rpy}"/> -->']
    lines.append('<robot name="basecal_base_calibration">')
    lines += [f'  <link name="{ln}"/>' for ln in links]
    for t in tree:
        xyz, rpy = " ".join(map(_f, t.xyz_m)), " ".join(map(_f, t.rpy))
        lines += [f"  <!-- {t.note} -->",
                  f'  <joint name="{t.parent}_to_{t.child}" type="fixed">',
                  f'    <parent link="{t.parent}"/>', f'    <child link="{t.child}"/>',
                  f'    <origin xyz="{xyz}" rpy="{rpy}"/>', "  </joint>"]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def _stp_args(t: ExportedTransform) -> list[str]:
    x, y, z = t.xyz_m
    qx, qy, qz, qw = t.quaternion_xyzw
    return ["--x", _f(x), "--y", _f(y), "--z", _f(z), "--qx", _f(qx), "--qy", _f(qy), "--qz", _f(qz),
            "--qw", _f(qw), "--frame-id", t.parent, "--child-frame-id", t.child]


def _dump_yaml(doc: Any) -> str:
    import yaml

    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=1000)


def to_tf(result: ResultDoc, transforms: list[ExportedTransform]) -> str:
    """A tf2 YAML: ``transforms`` of ``TransformStamped`` with each one's
    ``static_transform_publisher`` arguments (ROS 2 named form; the ROS 1
    positional form in a comment)."""
    tree = [t for t in transforms if not (t.parent != transforms[0].parent and t.child == transforms[0].child)]
    lines = [f"# {h}" for h in _header(result)]
    for t in tree:
        x, y, z = t.xyz_m
        qx, qy, qz, qw = t.quaternion_xyzw
        lines.append(f"# ros2 run tf2_ros static_transform_publisher {' '.join(_stp_args(t))}")
        lines.append(f"# rosrun tf2_ros static_transform_publisher {' '.join(map(_f, (x, y, z, qx, qy, qz, qw)))} "
                     f"{t.parent} {t.child}")
    doc = {"transforms": [
        {"header": {"frame_id": t.parent}, "child_frame_id": t.child,
         "transform": {"translation": dict(zip("xyz", map(float, t.xyz_m))),
                       "rotation": dict(zip("xyzw", map(float, t.quaternion_xyzw)))},
         "static_transform_publisher_args": _stp_args(t)}
        for t in tree]}
    return "\n".join(lines) + "\n" + _dump_yaml(doc)


def to_yaml(result: ResultDoc, transforms: list[ExportedTransform]) -> str:
    """A plain YAML: each transform's matrix, quaternion, rpy and ROS covariance, units stated."""
    doc = {
        "format": "basecal-export",
        "version": 1,
        "result": str(result.path),
        "source": result.source,
        "units": {"length": "m", "angle": "rad"},
        "rpy_convention": "ROS fixed axes X, Y, Z: R = Rz(yaw) Ry(pitch) Rx(roll)",
        "covariance_order": ["x", "y", "z", "roll", "pitch", "yaw"],
        "covariance_convention": "of the translation (m) and of a small rotation about the parent's fixed axes, "
                                 "R = exp([dtheta]x) R_hat (rad); row-major 6x6",
        "transforms": [],
    }
    for t in transforms:
        M = t.T.copy()
        M[:3, 3] /= 1000.0
        doc["transforms"].append({
            "parent_frame": t.parent,
            "child_frame": t.child,
            "note": t.note,
            "translation": [float(v) for v in t.xyz_m],
            "quaternion_xyzw": [float(v) for v in t.quaternion_xyzw],
            "rpy": [float(v) for v in t.rpy],
            "matrix": M.tolist(),
            "covariance": None if t.covariance_ros is None else t.covariance_ros.tolist(),
        })
    return "\n".join(f"# {h}" for h in _header(result)) + "\n" + _dump_yaml(doc)


#: Column names of the CSV export, in order.
CSV_COLUMNS = (["parent_frame", "child_frame", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw",
                "roll_rad", "pitch_rad", "yaw_rad"]
               + [f"cov_{a}_{b}" for a in ("x", "y", "z", "roll", "pitch", "yaw")
                  for b in ("x", "y", "z", "roll", "pitch", "yaw")])


def to_csv(result: ResultDoc, transforms: list[ExportedTransform]) -> str:
    """One row a transform: frames, translation (m), quaternion, rpy (rad), the 36
    covariance entries (empty where there is none)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for t in transforms:
        cov = [""] * 36 if t.covariance_ros is None else [_f(v) for v in t.covariance_ros.ravel()]
        w.writerow([t.parent, t.child, *map(_f, t.xyz_m), *map(_f, t.quaternion_xyzw), *map(_f, t.rpy), *cov])
    return buf.getvalue()


def export_result(result: ResultDoc, fmt: str, **kwargs) -> str:
    """The text of one export format (``kwargs`` as for :func:`transforms_of`)."""
    makers = {"urdf": to_urdf, "tf": to_tf, "yaml": to_yaml, "csv": to_csv}
    if fmt not in makers:
        raise ValueError(f"unknown format {fmt!r}; choose from {', '.join(FORMATS)}")
    return makers[fmt](result, transforms_of(result, **kwargs))
