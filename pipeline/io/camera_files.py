"""Camera intrinsics from a calibration file: OpenCV ``FileStorage`` or ROS ``camera_info`` / ``camera_calibration``.

:func:`read_camera` reads the file into a :class:`CameraIntrinsics` (OpenCV's
camera matrix and distortion coefficients, the calibrated image size), held to
the plausibility bounds of ``basecal run`` (:mod:`pipeline.io.limits`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import limits
from pipeline.io.dataset import DIST_COUNTS
from pipeline.io.sources import SourceError, _load_structured, _number, _numbers, _read_text

__all__ = ["CameraIntrinsics", "ROS_DISTORTION_MODELS", "read_camera"]

#: ROS distortion models and the number of OpenCV coefficients they hold.
ROS_DISTORTION_MODELS = {"plumb_bob": 5, "rational_polynomial": 8}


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
