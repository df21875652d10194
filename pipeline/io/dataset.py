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

The pieces live in their own modules, whose names are re-exported here:
the format's constants, errors and records in :mod:`pipeline.io.records`;
the field-by-field checks of a JSON value and the JSON text in
:mod:`pipeline.io.json_fields`; the validator of a manifest's sections (and
:func:`frame_cap`) in :mod:`pipeline.io.manifest_checks`. Loading stays here.

Nothing here modifies an input folder.
"""

from __future__ import annotations

import json
import os
import posixpath
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import limits
from pipeline.io.images import _decode, _DiskSource, _image_header, _ImageProblem, _read_capped
from pipeline.io.json_fields import (  # noqa: F401  (ROUNDED_RIGIDITY_TOL: public, re-exported)
    ROUNDED_RIGIDITY_TOL,
    _Checker,
    _parse_json,
    _shape_str,
    _to_jsonable,
    _typename,
)
from pipeline.io.manifest_checks import (  # noqa: F401  (the port's bounds and port_json: public, re-exported)
    PORT_INDEX_RANGE,
    PORT_NORMAL_MAX_RAD,
    _build_dataset,
    frame_cap,
    port_json,
)
from pipeline.io.records import (
    DIST_COUNTS,
    EXTENSION_PREFIX,
    FORMAT,
    IMAGE_EXTENSIONS,
    MANIFEST_KEYS,
    MANIFEST_NAME,
    SESSIONS,
    TRUTH_NAME,
    VERSION,
    AreaLaw,
    BadFrameError,
    CameraSpec,
    Dataset,
    DatasetError,
    DatasetWarning,
    Frame,
    RobotSpec,
    TargetSpec,
    _frame_context,
)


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
