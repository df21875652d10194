"""A rigid transform (e.g. the camera's pose on the base) from a YAML or JSON file.

:func:`read_transform` reads a 4x4 matrix, ``xyz`` + quaternion, or ``xyz`` +
``rpy`` (:func:`rpy_to_R`: ROS fixed axes), metres unless the file says
otherwise, into a rigid ``T`` in mm.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from cameras.transforms import check_rigid, quat_to_R
from pipeline.io import limits
from pipeline.io.sources import _UNITS_MM, SourceError, _load_structured, _number, _numbers, _unit

__all__ = ["read_transform", "rpy_to_R"]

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
