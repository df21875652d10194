"""The photographs' side of ``basecal dotgrid``: the calibration folder, every image's dots, the per-image records.

:func:`load_cal_folder` reads a folder in ROS-Industrial ``industrial_calibration``'s
layout (:class:`CalFolder`, :class:`CalImage`; :class:`FolderError` names the file
and the field); :func:`measure_folder` finds and measures the dot grid of every
image (:class:`Measured`); ``_images`` turns each found grid into the arrays the
diagnosis fits (``_Img``).  :mod:`synth.diagnosis.dotgrid` re-exports these names.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from cameras.transforms import make_T
from pipeline.vision.dotgrid import GridNotFound, GridSpec, find_dot_grid

__all__ = ["FolderError", "CalImage", "CalFolder", "load_cal_folder", "read_image", "Measured", "measure_folder"]

_CLIPPED_REL = 0.005  # a dot's surrounding paper within this share of the dot's depth from white is clipped
_MAX_SPACING_M = 1.0  # a dot spacing beyond this (m) is a unit mistake (industrial_calibration: metres)
_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


# =========================================================================== the folder
class FolderError(ValueError):
    """A calibration folder that cannot be read: the message names the file and the field."""


@dataclass(frozen=True, eq=False)
class CalImage:
    """One entry of the folder's image list.

    Attributes
    ----------
    name : str
        The image's path relative to the folder.
    path : Path
    T_base_flange : (4, 4) float or None
        The robot's flange pose when the image was taken, mm (``poses/*.yaml``:
        metres and a unit quaternion ``qx, qy, qz, qw``); None when not recorded.
    """

    name: str
    path: Path
    T_base_flange: np.ndarray | None


@dataclass(frozen=True, eq=False)
class CalFolder:
    """A calibration folder in the ``industrial_calibration`` layout.

    Attributes
    ----------
    root : Path
    K : (3, 3) float, px
        The nominal camera matrix.
    dist : (5,) float
        Nominal OpenCV distortion (zeros unless the folder gives some).
    grid : GridSpec
    images : tuple of CalImage
    sources : dict
        Which file gave the intrinsics, the grid and the image list.
    notes : tuple of str
        What was tolerated (keys not used, a guessed image list).
    """

    root: Path
    K: np.ndarray
    dist: np.ndarray
    grid: GridSpec
    images: tuple
    sources: dict
    notes: tuple


def _yaml(path: Path):
    import yaml  # PyYAML, installed with dask

    try:
        text = path.read_text()
    except OSError as exc:
        raise FolderError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise FolderError(f"{path}: not valid YAML{where}: {getattr(exc, 'problem', exc)}") from None


def _number(v, file: Path, key: str, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise FolderError(f"{file}: {key} must be a number, got {v!r}")
    if positive and not float(v) > 0:
        raise FolderError(f"{file}: {key} must be positive, got {v!r}")
    return float(v)


def _inside(root: Path, rel, file: Path, key: str) -> Path:
    if not isinstance(rel, str) or not rel.strip():
        raise FolderError(f"{file}: {key} must be a path relative to the folder, got {rel!r}")
    p = Path(rel)
    if p.is_absolute() or ".." in p.parts:
        raise FolderError(f"{file}: {key} {rel!r} leaves the folder (absolute or through '..')")
    return root / p


def _intrinsics(node, file: Path):
    """(K, dist) from an ``intrinsics`` mapping (fx, fy, cx, cy[, distortion]) or a ROS camera_info."""
    if isinstance(node, dict) and "camera_matrix" in node:  # ROS camera_info
        data = (node.get("camera_matrix") or {}).get("data")
        if not isinstance(data, list) or len(data) != 9:
            raise FolderError(f"{file}: camera_matrix.data must hold 9 numbers")
        K = np.array([_number(v, file, "camera_matrix.data") for v in data]).reshape(3, 3)
        dd = (node.get("distortion_coefficients") or {}).get("data") or []
        dist = np.zeros(5)
        dist[: min(5, len(dd))] = [_number(v, file, "distortion_coefficients.data") for v in dd[:5]]
        return K, dist
    if not isinstance(node, dict):
        raise FolderError(f"{file}: intrinsics must be a mapping with fx, fy, cx, cy, got {type(node).__name__}")
    vals = {}
    for k in ("fx", "fy", "cx", "cy"):
        if k not in node:
            raise FolderError(f"{file}: intrinsics.{k} is missing (the nominal intrinsics are fx, fy, cx, cy, px)")
        vals[k] = _number(node[k], file, f"intrinsics.{k}", positive=k in ("fx", "fy"))
    K = np.array([[vals["fx"], 0.0, vals["cx"]], [0.0, vals["fy"], vals["cy"]], [0.0, 0.0, 1.0]])
    dist = np.zeros(5)
    d = node.get("distortion")
    if isinstance(d, dict):
        for i, k in enumerate(("k1", "k2", "p1", "p2", "k3")):
            if k in d:
                dist[i] = _number(d[k], file, f"intrinsics.distortion.{k}")
    elif isinstance(d, list):
        if len(d) not in (4, 5):
            raise FolderError(f"{file}: intrinsics.distortion must hold 4 or 5 numbers [k1, k2, p1, p2, k3]")
        dist[: len(d)] = [_number(v, file, "intrinsics.distortion") for v in d]
    return K, dist


def _grid(node, file: Path) -> GridSpec:
    if not isinstance(node, dict):
        raise FolderError(f"{file}: target_finder must be a mapping (type, rows, cols, spacing)")
    kind = str(node.get("type", ""))
    if "ModifiedCircleGrid" not in kind:
        raise FolderError(f"{file}: target_finder.type {kind!r} is not a modified circle grid (a dot grid with a "
                          f"large origin dot), the only target this command reads")
    rc = {}
    for k in ("rows", "cols"):
        v = node.get(k)
        if isinstance(v, bool) or not isinstance(v, int) or v < 2:
            raise FolderError(f"{file}: target_finder.{k} must be an integer >= 2, got {v!r}")
        rc[k] = v
    if "spacing" not in node:
        raise FolderError(f"{file}: target_finder.spacing is missing (metres between dot centres)")
    s = _number(node["spacing"], file, "target_finder.spacing", positive=True)
    if s >= _MAX_SPACING_M:
        raise FolderError(f"{file}: target_finder.spacing {s:g} m is not a dot spacing: industrial_calibration "
                          f"gives it in metres (e.g. 0.0254)")
    return GridSpec(rc["rows"], rc["cols"], 1000.0 * s)


def _pose(path: Path, file: Path, key: str) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    node = _yaml(path)
    if not isinstance(node, dict):
        raise FolderError(f"{path}: a pose must be a mapping with x, y, z (m) and qx, qy, qz, qw")
    t = [_number(node.get(k), path, k) if k in node else None for k in ("x", "y", "z")]
    q = [_number(node.get(k), path, k) if k in node else None for k in ("qx", "qy", "qz", "qw")]
    if None in t or None in q:
        missing = [k for k, v in zip(("x", "y", "z", "qx", "qy", "qz", "qw"), t + q) if v is None]
        raise FolderError(f"{path}: pose field(s) {', '.join(missing)} missing (x, y, z in m; qx, qy, qz, qw)")
    qn = np.linalg.norm(q)
    if not abs(qn - 1.0) < 1e-3:
        raise FolderError(f"{path}: the quaternion (qx, qy, qz, qw) has norm {qn:.6g}, not 1")
    return make_T(Rotation.from_quat(np.array(q) / qn).as_matrix(), 1000.0 * np.array(t))


def _natural(name: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def load_cal_folder(path) -> CalFolder:
    """Read a calibration folder in ROS-Industrial ``industrial_calibration``'s layout.

    Layout::

        FOLDER/cal_data.yaml      the image list (``data: [{image: images/0.png, pose: poses/0.yaml}, ...]``,
                                  or the list itself), ``intrinsics: {fx, fy, cx, cy}`` and
                                  ``target_finder: {type: ModifiedCircleGridTargetFinder, rows, cols,
                                  spacing (m)}``
        FOLDER/images/*.png       the photographs
        FOLDER/poses/*.yaml       optional: the flange pose (x, y, z in m; qx, qy, qz, qw)

    Tolerated: the intrinsics in ``camera_intr.yaml`` (or ``camera_intr_nominal.yaml``,
    ``intrinsics.yaml``, or a ROS camera_info) and the target finder in
    ``target_finder.yaml`` beside it; an optional ``intrinsics.distortion``; no
    image list (every image in ``images/``, in natural order); keys that are not
    used (hand-eye guesses, detector thresholds: noted).  Required: the
    intrinsics, the grid, at least one image.

    Parameters
    ----------
    path : path-like
        The folder, or its ``cal_data.yaml``.

    Returns
    -------
    CalFolder

    Raises
    ------
    FolderError
        Naming the file and the field.
    """
    p = Path(path)
    root = p.parent if p.is_file() else p
    main = p if p.is_file() else root / "cal_data.yaml"
    if not root.is_dir():
        raise FolderError(f"{root}: no such folder")
    if not main.is_file():
        raise FolderError(f"{root}: no cal_data.yaml (the industrial_calibration layout: cal_data.yaml with the "
                          f"intrinsics, the grid and the image list; images/; poses/ optional)")
    doc = _yaml(main)
    notes, sources = [], {}
    if isinstance(doc, list):
        data, cfg = doc, {}
    elif isinstance(doc, dict):
        data, cfg = doc.get("data"), doc
    elif doc is None:
        data, cfg = None, {}
    else:
        raise FolderError(f"{main}: expected a mapping (data, intrinsics, target_finder), got {type(doc).__name__}")

    # intrinsics
    K = dist = None
    if "intrinsics" in cfg:
        K, dist = _intrinsics(cfg["intrinsics"], main)
        sources["intrinsics"] = main.name
    else:
        for name in ("camera_intr.yaml", "camera_intr_nominal.yaml", "intrinsics.yaml"):
            f = root / name
            if f.is_file():
                node = _yaml(f)
                K, dist = _intrinsics(node.get("intrinsics", node) if isinstance(node, dict) else node, f)
                sources["intrinsics"] = name
                break
    if K is None:
        raise FolderError(f"{main}: intrinsics are missing (intrinsics: {{fx, fy, cx, cy}} in px, here or in "
                          f"camera_intr.yaml)")
    # grid
    if "target_finder" in cfg:
        grid = _grid(cfg["target_finder"], main)
        sources["grid"] = main.name
    elif (root / "target_finder.yaml").is_file():
        node = _yaml(root / "target_finder.yaml")
        grid = _grid(node.get("target_finder", node) if isinstance(node, dict) else node, root / "target_finder.yaml")
        sources["grid"] = "target_finder.yaml"
    else:
        raise FolderError(f"{main}: target_finder is missing (type: ModifiedCircleGridTargetFinder, rows, cols, "
                          f"spacing in m; here or in target_finder.yaml)")
    unused = sorted(k for k in cfg if k not in ("data", "intrinsics", "target_finder"))
    if unused:
        notes.append("not used: " + ", ".join(unused))

    # images (and poses)
    entries = []
    if data is None:
        imgs = sorted((f for f in (root / "images").glob("*") if f.suffix.lower() in _IMAGE_EXT),
                      key=lambda f: _natural(f.name)) if (root / "images").is_dir() else []
        if not imgs:
            raise FolderError(f"{main}: no image list (data:) and no images in {root / 'images'}")
        entries = [{"image": f"images/{f.name}"} for f in imgs]
        notes.append(f"no image list: the {len(imgs)} images of images/ in natural order")
        sources["images"] = "images/"
    else:
        if not isinstance(data, list) or not data:
            raise FolderError(f"{main}: data must be a non-empty list of {{image, pose}} entries")
        entries = data
        sources["images"] = main.name
    images = []
    for i, e in enumerate(entries):
        key = f"data[{i}]"
        if isinstance(e, str):
            e = {"image": e}
        if not isinstance(e, dict) or "image" not in e:
            raise FolderError(f"{main}: {key} must be a mapping with an image (and a pose), got {e!r}")
        ip = _inside(root, e["image"], main, f"{key}.image")
        if not ip.is_file():
            raise FolderError(f"{main}: {key}.image {e['image']!r}: no such file")
        T = None
        if e.get("pose") is not None:
            pp = _inside(root, e["pose"], main, f"{key}.pose")
            if not pp.is_file():
                raise FolderError(f"{main}: {key}.pose {e['pose']!r}: no such file")
            T = _pose(pp, main, f"{key}.pose")
        images.append(CalImage(name=str(e["image"]), path=ip, T_base_flange=T))
    return CalFolder(root=root, K=K, dist=dist, grid=grid, images=tuple(images), sources=sources, notes=tuple(notes))


def read_image(path) -> np.ndarray:
    """An image file as an array, colour in RGB order (OpenCV, unchanged depth)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FolderError(f"{path}: cannot read the image")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return img


@dataclass(frozen=True, eq=False)
class Measured:
    """Every image's dot grid.

    Attributes
    ----------
    folder : CalFolder
    grids : tuple of DotGrid
        The images whose grid was found, in folder order.
    images : tuple of CalImage
        Their entries.
    failed : tuple of (str, str)
        The images without a grid, and why.
    image_size : tuple of int
        ``(width, height)``, px.
    """

    folder: CalFolder
    grids: tuple
    images: tuple
    failed: tuple
    image_size: tuple


def measure_folder(folder: CalFolder, *, progress: Callable | None = None) -> Measured:
    """Find and measure the dot grid in every image of a folder.

    Parameters
    ----------
    folder : CalFolder
    progress : callable, optional
        Called with (done, total) after each image.

    Returns
    -------
    Measured

    Raises
    ------
    FolderError
        Images of different sizes, or no image with the grid (the message gives
        the first image's reason).
    """
    grids, imgs, failed, size = [], [], [], None
    for k, im in enumerate(folder.images):
        a = read_image(im.path)
        s = (a.shape[1], a.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise FolderError(f"{im.path}: image is {s[0]} x {s[1]} px, the first was {size[0]} x {size[1]}")
        try:
            grids.append(find_dot_grid(a, folder.grid, name=im.name))
            imgs.append(im)
        except GridNotFound as exc:
            failed.append((im.name, str(exc)))
        if progress is not None:
            progress(k + 1, len(folder.images))
    if not grids:
        raise FolderError(f"no image of {folder.root} shows the {folder.grid.rows} x {folder.grid.cols} grid: "
                          f"{failed[0][1]}")
    return Measured(folder=folder, grids=tuple(grids), images=tuple(imgs), failed=tuple(failed), image_size=size)


# =========================================================================== per-image data
@dataclass(frozen=True, eq=False)
class _Img:
    """One image's dots as arrays (the big dot is index 0)."""

    name: str
    cols: int
    p_target: np.ndarray
    uv: np.ndarray
    area: np.ndarray
    ok: np.ndarray  # measured dots
    small: np.ndarray  # the dots of the common size (all but the origin dot)
    feature_f: np.ndarray  # paper darkening over the dot's contrast (vignetting)
    blur: float
    radius_px: float  # median equivalent radius of the common dots
    axis_ratio: float  # median minor over major axis
    contrast: float
    noise: float
    T_base_flange: np.ndarray | None


def _images(m: Measured) -> list[_Img]:
    out = []
    for g, im in zip(m.grids, m.images):
        ok = g.ok.copy()
        small = np.ones(g.grid.n, bool)
        small[0] = False
        plateau = g.contrast * g.noise_std
        f = np.where(plateau > 0, g.background / np.where(plateau > 0, plateau, 1.0), np.nan)
        unclipped = ok & (g.background > _CLIPPED_REL * plateau)
        noise = float(np.nanmedian(g.noise_std[unclipped])) if unclipped.any() else float(np.nanmedian(g.noise_std))
        sel = ok & small
        out.append(_Img(name=g.name, cols=g.grid.cols, p_target=g.points_target(), uv=np.asarray(g.centroid_uv),
            area=np.asarray(g.area_px2), ok=ok, small=small, feature_f=f, blur=float(np.nanmedian(g.edge_blur_px[ok])),
            radius_px=float(np.median(np.sqrt(g.area_px2[sel] / math.pi))),
            axis_ratio=float(np.median(g.semi_axes[sel, 1] / g.semi_axes[sel, 0])),
            contrast=float(np.nanmedian(g.contrast[ok])), noise=noise, T_base_flange=im.T_base_flange))
    return out
