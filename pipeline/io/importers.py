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

The readers live in :mod:`pipeline.io.camera_files`,
:mod:`pipeline.io.transform_files`, :mod:`pipeline.io.joint_logs`,
:mod:`pipeline.io.robot_files` and :mod:`pipeline.io.image_sets` (what they
share, :class:`SourceError` included, in :mod:`pipeline.io.sources`); their
names are re-exported here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io.camera_files import ROS_DISTORTION_MODELS, CameraIntrinsics, read_camera
from pipeline.io.dataset import FORMAT, VERSION
from pipeline.io.image_sets import (
    DEFAULT_TIME_TOLERANCE_S,
    MATCH_MODES,
    ImageRef,
    match_joints,
    session_images,
    table_images,
)
from pipeline.io.joint_logs import JointRow, JointTable, read_joints
from pipeline.io.robot_files import read_dh, urdf_robot
from pipeline.io.sources import SourceError
from pipeline.io.transform_files import read_transform, rpy_to_R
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
