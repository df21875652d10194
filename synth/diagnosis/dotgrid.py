"""The camera stage on real photographs of a dot grid: where the model and the photographs differ, and why.

Input is a folder as ROS-Industrial's ``industrial_calibration`` writes it
(:func:`load_cal_folder`): ``cal_data.yaml`` with the nominal intrinsics, the
grid (rows, cols, spacing) and the image list, ``images/``, and ``poses/`` when
the robot's poses were recorded.  Every image's dots are found and measured
(:func:`pipeline.vision.dotgrid.find_dot_grid`); the PnP pose of the grid gives a
reference depth for every dot; depth from each dot's area is compared with it.

The model and its stages
------------------------
The *nominal* model is the paper's: the nominal pinhole ``K`` (no distortion),
and depth from area by eq 17 (a disc facing the camera; its constant, the dot
radius, calibrated on other images).  Its departures from the photographs are
measured stage by stage, in the vocabulary of ``basecal diagnose``:

``image``
    Physically meaningful statistics of the dots and the paper: contrast, the
    edge blur (PSF sigma of the edge fit), the paper's brightness against the
    field radius (vignetting), the share of dots whose surrounding paper clips
    at white.  Descriptive; the nominal image model (a linear sensor, uniform
    light, nothing clipped) is departed from where ``significant``.
``centroid`` (px)
    RMS length of the PnP reprojection residual of the held-out images, each
    with its own pose and the camera fitted on the other images.
``area`` (%)
    RMS of ``log(A_measured / A_model)`` (relative area) of the held-out dots,
    the model's area from the reference pose.
``depth`` (mm)
    RMS of depth from area minus the reference depth, held-out dots.

The reference pose of every image is PnP under the camera the ``centroid``
stage's verdict selects, fitted on all images (with no verdict: the nominal
camera); ``reference`` in the output says which.

Noise floors
------------
The same statistic on synthetic dots (:func:`render_dot`: a disc of the
measured size, blur, contrast and noise, 8 x 8 supersampled) measured by the
same extractor, repeated: what the extraction alone would give on a perfect
model.  ``ratio`` = gap / floor; a stage is ``significant`` when the ratio
passes both a chi-square test (0.1 %) and :data:`SIGNIFICANT_RATIO` (the floor
is a simulation, with its own uncertainty).

Candidate effects
-----------------
Each a named switch of the model (:data:`EFFECTS`, a registry), fitted on the
training images (or dots) and scored on the held-out ones (leave one image
out; a folder of one image: two folds of alternate dots):

``radial_distortion`` (k1, k2), ``tangential_distortion`` (p1, p2),
``focal_error`` (fx, fy), ``principal_point_offset`` (cx, cy): the camera,
fitted by ``cv2.calibrateCamera`` from the nominal K (stage ``centroid``; it
also moves the areas: the distortion's local magnification).
``disc_tilt`` (none): a tilted disc images to an ellipse whose area falls with
the cosine of the tilt (and grows off the axis), which eq 17 ignores; the PnP
normal of the image gives the tilt (stage ``area``).
``edge_bias`` (b, px): the silhouette's edge lies ``b`` px outside (inside)
the printed disc's image, whatever the depth: a threshold bias of the image
chain (sharpening, clipping, gamma).  A printing bias (ink spread, mm) scales
with the dot and is the calibrated radius itself, so it is not separable.
``vignetting`` (beta, px): the edge moves with the local paper level (the
fall-off towards the field's edge, and where the white clips less).
``blur_pixelisation`` (none): the extractor's own bias for dots of this
size and blur, simulated (:func:`extraction_bias`), subtracted.

The area-stage effects are linear in the equivalent radius
``sqrt(A / pi) = r rho + b + beta f - delta``, (``rho``: the model's image radius
of a 1 mm disc at the reference pose, ``f``: the paper's darkening over the
dot's contrast, ``delta``: the simulated bias), so each is one least-squares
fit on the training dots.

Ranking and verdict: every candidate alone is scored by its held-out shrink
``1 - excess_after / excess_before`` (``excess = sqrt(gap^2 - floor^2)``) at its
stage, with a BIC-like score ``n ln(gap_before^2 / gap_after^2) - k ln(n_train)``.
The verdict is built greedily, stage by stage in chain order: the best
candidate is added while its score is positive and it removes at least
:data:`MIN_STEP_SHRINK` of the remaining excess.  ``unexplained`` is the share of
each stage's excess that remains after the verdict; what remains is reported
as such, never forced onto a candidate.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from cameras.distortion import distort_pixels, undistort_pixels
from cameras.transforms import kabsch, make_T
from pipeline.vision.blobs import BlobRejected, extract_blob
from pipeline.vision.dotgrid import (
    DOT_PARAMS,
    GridNotFound,
    GridSpec,
    area_law_depth_mm,
    calibrate_intrinsics,
    disc_model_area_px2,
    disc_model_depth_mm,
    find_dot_grid,
    grid_pose,
)

__all__ = [
    "FolderError",
    "CalImage",
    "CalFolder",
    "load_cal_folder",
    "read_image",
    "Measured",
    "measure_folder",
    "Effect",
    "EFFECTS",
    "register",
    "ModelSpec",
    "render_dot",
    "extraction_bias",
    "diagnose",
    "export_basecal",
    "SIGNIFICANT_RATIO",
    "MIN_STEP_SHRINK",
]

#: A stage is significant only when its gap is at least this many times its floor.
SIGNIFICANT_RATIO = 1.5
#: A candidate joins the verdict only when it removes at least this share of the remaining excess.
MIN_STEP_SHRINK = 0.05
_CHI2_P = 1e-3  # the chi-square test's false-alarm rate
_CLIPPED_REL = 0.005  # a dot's surrounding paper within this share of the dot's depth from white is clipped
_SIM_DRAWS = 16  # synthetic dots a condition, for the floors and the blur bias
_SIM_SCALES = (0.6, 0.8, 1.0, 1.25, 1.6)  # the blur bias table's radii, times an image's median dot radius
_SS = 8  # supersampling of the synthetic dots
_CLIP_SIGMA = 4.0  # area fits: training dots beyond this many robust sigmas are left out
_MAX_SPACING_M = 1.0  # a dot spacing beyond this (m) is a unit mistake (industrial_calibration: metres)
_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
STAGES = ("image", "centroid", "area", "depth")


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


# =========================================================================== synthetic dots
def render_dot(radius_px: float, *, blur_px: float, paper: float, ink: float, noise: float,
               rng: np.random.Generator, axis_ratio: float = 1.0, size: int | None = None):
    """A synthetic printed dot: a dark ellipse on paper, blurred, pixel-integrated, noisy, 8-bit.

    Parameters
    ----------
    radius_px : float
        Equivalent radius ``sqrt(a b)``, px.
    blur_px : float
        Gaussian PSF sigma before the pixels integrate, px.
    paper, ink : float
        Grey levels of the paper and of the dot.
    noise : float
        Gaussian noise sigma, grey levels.
    rng : numpy.random.Generator
    axis_ratio : float
        Minor over major axis (a tilted dot), major along u.
    size : int, optional
        Image side, px (default about 5 radii).

    Returns
    -------
    image : (size, size) uint8
    centre_uv : (2,) float, px
    area_px2 : float
        The exact silhouette area, ``pi a b``.
    """
    n = int(size or max(15, 2 * int(math.ceil(2.5 * radius_px)) + 5))
    c = 0.5 * (n - 1) + rng.uniform(-0.5, 0.5, 2)
    a = radius_px / math.sqrt(axis_ratio)
    b = radius_px * math.sqrt(axis_ratio)
    y, x = (np.mgrid[0 : n * _SS, 0 : n * _SS] + 0.5) / _SS - 0.5
    inside = ((x - c[0]) / a) ** 2 + ((y - c[1]) / b) ** 2 <= 1.0
    img = np.where(inside, ink, paper).astype(np.float32)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px * _SS)
    img = img.reshape(n, _SS, n, _SS).mean(axis=(1, 3)) + rng.normal(0.0, noise, (n, n))
    return np.clip(np.round(img), 0, 255).astype(np.uint8), c, math.pi * a * b


def _simulate(radius_px, blur_px, contrast, noise, rng, axis_ratio=1.0, draws=_SIM_DRAWS):
    """Relative area errors and centroid errors (px) of the extractor on synthetic dots."""
    noise = max(float(noise), 0.3)
    ink = 230.0 - min(200.0, contrast * noise)
    e_a, e_c = [], []
    for _ in range(draws):
        img, c, area = render_dot(radius_px, blur_px=blur_px, paper=230.0, ink=ink, noise=noise, rng=rng,
                                  axis_ratio=axis_ratio)
        try:
            b = extract_blob(img, params=DOT_PARAMS, min_area_px2=1.0)
        except BlobRejected:
            continue
        e_a.append(b.area_px2 / area - 1.0)
        e_c.append(b.centroid_uv - c)
    return np.array(e_a), np.array(e_c).reshape(-1, 2)


def extraction_bias(radii_px, *, blur_px: float, contrast: float, noise: float, rng: np.random.Generator,
                    axis_ratio: float = 1.0) -> dict:
    """The extractor's own errors on synthetic dots (:func:`render_dot`) of given radii.

    Parameters
    ----------
    radii_px : sequence of float
        Equivalent radii, px.
    blur_px, contrast, noise : float
        The conditions: PSF sigma (px), plateau over noise, noise (grey levels).
    rng : numpy.random.Generator
    axis_ratio : float
        Minor over major axis of the dots.

    Returns
    -------
    dict
        ``radii`` (M,) px; ``bias`` (M,) px, the mean of ``sqrt(A_measured / pi) - r``;
        ``area_std`` (M,), the relative area's standard deviation; ``centroid_ms``
        (M,) px^2, the mean squared centroid error (both axes).
    """
    radii = np.asarray(radii_px, float)
    bias, astd, cms = [], [], []
    for r in radii:
        e_a, e_c = _simulate(float(r), blur_px, contrast, noise, rng, axis_ratio=axis_ratio)
        ok = e_a.size > 1
        bias.append(float(r) * (math.sqrt(1.0 + float(np.mean(e_a))) - 1.0) if ok else 0.0)
        astd.append(float(np.std(e_a)) if ok else math.nan)
        cms.append(float(np.mean(np.sum(e_c**2, axis=1))) if ok else math.nan)
    return {"radii": radii, "bias": np.array(bias), "area_std": np.array(astd), "centroid_ms": np.array(cms)}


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


def _folds(imgs: list[_Img]) -> list[tuple[list[np.ndarray], list[np.ndarray]]]:
    """(train masks, test masks) a fold, one mask an image: leave one image out; one image: alternate dots."""
    n = len(imgs)
    if n >= 2:
        folds = []
        for h in range(n):
            tr = [im.ok.copy() if k != h else np.zeros_like(im.ok) for k, im in enumerate(imgs)]
            te = [im.ok.copy() if k == h else np.zeros_like(im.ok) for k, im in enumerate(imgs)]
            folds.append((tr, te))
        return folds
    im = imgs[0]
    rows, cols = np.divmod(np.arange(len(im.ok)), im.cols)
    parity = (rows + cols) % 2 == 0
    return [([im.ok & parity], [im.ok & ~parity]), ([im.ok & ~parity], [im.ok & parity])]


# =========================================================================== effects and models
@dataclass(frozen=True)
class ModelSpec:
    """Which parts of the image-to-depth model are modelled (the nominal model: none).

    Attributes
    ----------
    dist_terms : frozenset of str
        Distortion coefficients fitted (``k1 k2``, ``p1 p2``).
    fit_focal, fit_centre : bool
        Camera matrix entries fitted.
    area_model : {'law', 'disc'}
        Eq 17 (a facing disc) or the tilted disc.
    edge_bias, vignetting, blur : bool
        The area-stage terms (see the module notes).
    """

    dist_terms: frozenset = frozenset()
    fit_focal: bool = False
    fit_centre: bool = False
    area_model: str = "law"
    edge_bias: bool = False
    vignetting: bool = False
    blur: bool = False

    @property
    def camera_key(self) -> tuple:
        return (tuple(sorted(self.dist_terms)), self.fit_focal, self.fit_centre)

    @property
    def dist_model(self) -> str:
        t = self.dist_terms
        return {frozenset(): "none", frozenset({"k1", "k2"}): "k1k2", frozenset({"p1", "p2"}): "p1p2",
                frozenset({"k1", "k2", "p1", "p2"}): "k1k2p1p2"}[frozenset(t)]


@dataclass(frozen=True)
class Effect:
    """A candidate unmodelled effect: a switch of the :class:`ModelSpec`.

    Attributes
    ----------
    name : str
    stage : str
        The stage it is scored at (``centroid`` or ``area``).
    params : tuple of str
        What it fits (its count is the parsimony penalty's ``k``).
    description : str
    change : dict
        The :class:`ModelSpec` fields it sets (a frozenset is added to the field's).
    """

    name: str
    stage: str
    params: tuple
    description: str
    change: dict = field(default_factory=dict)

    def apply(self, spec: ModelSpec) -> ModelSpec:
        """The model with this effect modelled too."""
        kw = {k: (getattr(spec, k) | v if isinstance(v, frozenset) else v) for k, v in self.change.items()}
        return replace(spec, **kw)


#: The candidate effects by name, in registration order.
EFFECTS: dict[str, Effect] = {}


def register(effect: Effect) -> Effect:
    """Add a candidate to :data:`EFFECTS` (a new effect is one call, no caller changes)."""
    EFFECTS[effect.name] = effect
    return effect


for _e in (
    Effect("radial_distortion", "centroid", ("k1", "k2"),
           "radial lens distortion (OpenCV k1, k2)", {"dist_terms": frozenset({"k1", "k2"})}),
    Effect("tangential_distortion", "centroid", ("p1", "p2"),
           "decentring (tangential) lens distortion (OpenCV p1, p2)", {"dist_terms": frozenset({"p1", "p2"})}),
    Effect("focal_error", "centroid", ("fx", "fy"), "the nominal focal lengths are wrong", {"fit_focal": True}),
    Effect("principal_point_offset", "centroid", ("cx", "cy"), "the nominal principal point is wrong",
           {"fit_centre": True}),
    Effect("disc_tilt", "area", (), "tilted discs image to smaller ellipses (cos of the tilt), which eq 17 ignores",
           {"area_model": "disc"}),
    Effect("edge_bias", "area", ("b_px",),
           "the dot's edge is found b px off the printed disc's, whatever the depth (threshold bias)",
           {"edge_bias": True}),
    Effect("vignetting", "area", ("beta_px",),
           "the edge moves with the local paper level (fall-off towards the field's edge, clipping)",
           {"vignetting": True}),
    Effect("blur_pixelisation", "area", (), "the extractor's own bias for dots of this size and blur (simulated)",
           {"blur": True}),
):
    register(_e)


@dataclass(frozen=True, eq=False)
class _Camera:
    K: np.ndarray
    dist: np.ndarray

    @property
    def ideal(self) -> bool:
        return not np.any(self.dist)


def _fit_camera(spec: ModelSpec, imgs, masks, K0, image_size) -> _Camera:
    if spec.camera_key == ((), False, False):
        return _Camera(K0, np.zeros(5))
    sel = [k for k, m in enumerate(masks) if m.sum() >= 6]
    cal = calibrate_intrinsics([imgs[k].p_target for k in sel], [imgs[k].uv for k in sel], image_size, K0,
                               model=spec.dist_model if spec.dist_model != "p1p2" else "k1k2p1p2",
                               fit_focal=spec.fit_focal, fit_centre=spec.fit_centre, used=[masks[k] for k in sel])
    dist = cal.dist.copy()
    if spec.dist_model == "p1p2":  # tangential alone: refit with k1, k2 held at zero
        dist = _fit_tangential(imgs, masks, sel, cal.K, image_size)
    return _Camera(cal.K, dist)


def _fit_tangential(imgs, masks, sel, K, image_size) -> np.ndarray:
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
             | cv2.CALIB_FIX_FOCAL_LENGTH | cv2.CALIB_FIX_PRINCIPAL_POINT)
    obj = [np.asarray(imgs[k].p_target, np.float32)[masks[k]] for k in sel]
    img = [np.asarray(imgs[k].uv, np.float32)[masks[k]] for k in sel]
    _, _, d, _, _ = cv2.calibrateCamera(obj, img, tuple(image_size), K.copy(), np.zeros(5), flags=flags)
    return np.ravel(d)[:5].astype(np.float64)


def _mag(cam: _Camera, uv_ideal: np.ndarray) -> np.ndarray:
    """The distortion's local area magnification at ideal pixels (1 for an ideal pinhole)."""
    if cam.ideal:
        return np.ones(len(uv_ideal))
    h = 0.5
    du = distort_pixels(cam.K, cam.dist, uv_ideal + [h, 0]) - distort_pixels(cam.K, cam.dist, uv_ideal - [h, 0])
    dv = distort_pixels(cam.K, cam.dist, uv_ideal + [0, h]) - distort_pixels(cam.K, cam.dist, uv_ideal - [0, h])
    return np.abs(du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]) / (4 * h * h)


@dataclass(frozen=True, eq=False)
class _Ref:
    """The reference geometry of one image: dot centres in the camera frame and the normal."""

    p_camera: np.ndarray
    normal: np.ndarray
    rms_px: float


def _unit_radius(spec: ModelSpec, cam: _Camera, ref: _Ref) -> np.ndarray:
    """rho: the model's equivalent image radius (px) of a 1 mm dot at the reference pose."""
    p = ref.p_camera
    uv_ideal = p[:, :2] / p[:, 2:3] * cam.K[[0, 1], [0, 1]] + cam.K[:2, 2]
    if spec.area_model == "disc":
        a1 = disc_model_area_px2(cam.K, p, ref.normal, 1.0)
    else:
        a1 = math.pi * cam.K[0, 0] * cam.K[1, 1] / p[:, 2] ** 2
    return np.sqrt(a1 * _mag(cam, uv_ideal) / math.pi)


def _design(spec: ModelSpec, rho: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Columns of the equivalent-radius model: r rho [+ b] [+ beta f]."""
    cols = [rho]
    if spec.edge_bias:
        cols.append(np.ones_like(rho))
    if spec.vignetting:
        cols.append(np.nan_to_num(f, nan=0.0))
    return np.column_stack(cols)


@dataclass(frozen=True, eq=False)
class _Fitted:
    spec: ModelSpec
    cam: _Camera
    coef: np.ndarray  # r (mm), [b (px)], [beta (px)]
    n_train: int

    @property
    def radius_mm(self) -> float:
        return float(self.coef[0])

    def params(self) -> dict:
        out = {}
        if self.spec.dist_terms:
            for k, i in (("k1", 0), ("k2", 1), ("p1", 2), ("p2", 3)):
                if k in self.spec.dist_terms:
                    out[k] = float(self.cam.dist[i])
        if self.spec.fit_focal:
            out["fx"], out["fy"] = float(self.cam.K[0, 0]), float(self.cam.K[1, 1])
        if self.spec.fit_centre:
            out["cx"], out["cy"] = float(self.cam.K[0, 2]), float(self.cam.K[1, 2])
        out["radius_mm"] = float(self.coef[0])
        j = 1
        if self.spec.edge_bias:
            out["b_px"] = float(self.coef[j])
            j += 1
        if self.spec.vignetting:
            out["beta_px"] = float(self.coef[j])
        return out


class _Context:
    """What every fit and score of one folder shares: the images, references, floors, caches."""

    def __init__(self, imgs: list[_Img], K0, image_size, rng: np.random.Generator):
        self.imgs, self.K0, self.image_size = imgs, np.asarray(K0, float), tuple(image_size)
        self.folds = _folds(imgs)
        self._cams: dict = {}
        self.rng = rng
        # the extractor's own errors at each image's conditions (dot size, shape, blur, contrast, noise)
        self.sims = [extraction_bias(im.radius_px * np.array(_SIM_SCALES), blur_px=im.blur, contrast=im.contrast,
                                     noise=im.noise, rng=rng, axis_ratio=im.axis_ratio) for im in imgs]
        self.refs: list[_Ref] = []
        self.ref_label = "nominal camera"

    def set_reference(self, spec: ModelSpec) -> _Camera:
        """PnP of every image under the camera ``spec`` fits on all images."""
        cam = _fit_camera(spec, self.imgs, [im.ok for im in self.imgs], self.K0, self.image_size)
        self.refs = []
        for im in self.imgs:
            pose = grid_pose(im.p_target, im.uv, cam.K, cam.dist, used=im.ok)
            self.refs.append(_Ref(pose.p_camera, pose.normal_camera, pose.rms_px))
        self.ref_cam = cam
        return cam

    def delta(self, k: int, R: np.ndarray) -> np.ndarray:
        return np.interp(R, self.sims[k]["radii"], self.sims[k]["bias"])

    def camera(self, spec: ModelSpec, fold: int) -> _Camera:
        key = (spec.camera_key, fold)
        if key not in self._cams:
            self._cams[key] = _fit_camera(spec, self.imgs, self.folds[fold][0], self.K0, self.image_size)
        return self._cams[key]

    def fit(self, spec: ModelSpec, fold: int) -> _Fitted:
        cam = self.camera(spec, fold)
        train = self.folds[fold][0]
        X, y = [], []
        for k, (im, m) in enumerate(zip(self.imgs, train)):
            sel = m & im.small
            if not sel.any():
                continue
            rho = _unit_radius(spec, cam, self.refs[k])[sel]
            R = np.sqrt(im.area[sel] / math.pi)
            if spec.blur:
                R = R - self.delta(k, R)
            X.append(_design(spec, rho, im.feature_f[sel]))
            y.append(R)
        X, y = np.vstack(X), np.concatenate(y)
        keep = np.ones(len(y), bool)
        for _ in range(3):  # least squares, leaving out gross outliers
            coef = np.linalg.lstsq(X[keep], y[keep], rcond=None)[0]
            r = y - X @ coef
            s = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep])))
            new = np.abs(r) <= _CLIP_SIGMA * max(s, 1e-9)
            if np.array_equal(new, keep):
                break
            keep = new
        return _Fitted(spec, cam, coef, int(keep.sum()))

    def score(self, fitted: _Fitted, fold: int) -> dict:
        """Held-out residuals of one fold: centroid (px, 2-D), log area ratio, depth error (mm), depth (mm)."""
        spec, cam = fitted.spec, fitted.cam
        out = {"centroid": [], "area": [], "depth": [], "z": [], "image": []}
        for k, (im, m) in enumerate(zip(self.imgs, self.folds[fold][1])):
            if not m.any():
                continue
            pose = grid_pose(im.p_target, im.uv, cam.K, cam.dist, used=m)
            out["centroid"].append(np.linalg.norm(pose.residual_uv[m], axis=1))
            sel = m & im.small
            ref = self.refs[k]
            rho = _unit_radius(spec, cam, ref)[sel]
            X = _design(spec, rho, im.feature_f[sel])
            R_meas = np.sqrt(im.area[sel] / math.pi)
            R_model = X @ fitted.coef
            d = self.delta(k, R_model) if spec.blur else 0.0
            out["area"].append(2.0 * np.log(R_meas / (R_model + d)))
            # depth: the corrected area through the model's inverse
            extra = X[:, 1:] @ fitted.coef[1:] if X.shape[1] > 1 else 0.0
            R_true = np.maximum(R_meas - (self.delta(k, R_meas) if spec.blur else 0.0) - extra, 1e-3)
            uv = im.uv[sel]
            if not cam.ideal:
                uv = undistort_pixels(cam.K, cam.dist, uv, strict=False)
            a_ideal = math.pi * R_true**2
            if not cam.ideal:
                a_ideal = a_ideal / _mag(cam, uv)
            if spec.area_model == "disc":
                z = disc_model_depth_mm(uv, a_ideal, fitted.radius_mm, cam.K, pose.normal_camera)
            else:
                z = area_law_depth_mm(a_ideal, fitted.radius_mm, cam.K)
            out["depth"].append(z - ref.p_camera[sel, 2])
            out["z"].append(ref.p_camera[sel, 2])
            out["image"].append(np.full(int(sel.sum()), k))
        return {key: np.concatenate(v) if v else np.zeros(0) for key, v in out.items()}

    def evaluate(self, spec: ModelSpec) -> dict:
        """All folds: held-out residuals (concatenated) and the fitted parameters of each fold."""
        parts, params, n_train = [], [], []
        for f in range(len(self.folds)):
            fitted = self.fit(spec, f)
            parts.append(self.score(fitted, f))
            params.append(fitted.params())
            n_train.append(fitted.n_train)
        res = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
        res["params"] = {k: float(np.median([p[k] for p in params])) for k in params[0]}
        res["n_train"] = int(np.median(n_train))
        return res


def _rms(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _gaps(res: dict) -> dict:
    return {"centroid": _rms(res["centroid"]), "area": 100.0 * _rms(res["area"]), "depth": _rms(res["depth"])}


def _excess(gap: float, floor: float) -> float:
    return math.sqrt(max(gap * gap - floor * floor, 0.0))


# =========================================================================== the diagnosis
def _floors(ctx: _Context) -> dict:
    """Noise floors of the centroid (px), area (%) and depth (mm) stages: the simulated extractor at each
    image's conditions (its median dot size and shape, blur, contrast and noise)."""
    c2, a2, d2, w = [], [], [], []
    mid = list(_SIM_SCALES).index(1.0)
    for k, im in enumerate(ctx.imgs):
        sim = ctx.sims[k]
        if not np.isfinite(sim["area_std"][mid]):
            continue
        sel = im.ok & im.small
        n = int(sel.sum())
        dof = max(1.0 - 6.0 / (2.0 * max(int(im.ok.sum()), 4)), 0.1)  # the pose's six parameters
        c2.append(float(sim["centroid_ms"][mid]) * dof)
        var_a = float(sim["area_std"][mid]) ** 2
        a2.append(var_a)
        z = ctx.refs[k].p_camera[sel, 2]
        d2.append(float(np.mean((0.5 * z) ** 2)) * var_a)
        w.append(n)
    w = np.array(w, float)
    return {"centroid": math.sqrt(np.average(c2, weights=w)), "area": 100.0 * math.sqrt(np.average(a2, weights=w)),
            "depth": math.sqrt(np.average(d2, weights=w))}


def _significant(gap: float, floor: float, n: int) -> tuple[float, bool]:
    from scipy.stats import chi2

    ratio = gap / floor if floor > 0 else math.inf
    crit = math.sqrt(chi2.ppf(1.0 - _CHI2_P, max(n, 1)) / max(n, 1))
    return ratio, bool(ratio > max(crit, SIGNIFICANT_RATIO))


def _image_stage(m: Measured, imgs: list[_Img]) -> list[dict]:
    """Image statistics: contrast, edge blur, vignetting (paper level against field radius), clipping."""
    W, H = m.image_size
    half_diag = 0.5 * math.hypot(W, H)
    bl, co, clipped, rr, paper = [], [], [], [], []
    for g, im in zip(m.grids, imgs):
        ok = im.ok
        bl.append(np.asarray(g.edge_blur_px)[ok & np.isfinite(g.edge_blur_px)])
        co.append(np.asarray(g.contrast)[ok])
        clipped.append((np.asarray(g.background) <= _CLIPPED_REL * np.asarray(g.contrast) * np.asarray(g.noise_std))[ok])
        rr.append(np.hypot(im.uv[ok, 0] - 0.5 * (W - 1), im.uv[ok, 1] - 0.5 * (H - 1)) / half_diag)
        paper.append(np.asarray(g.background)[ok])
    bl, co, clipped, rr, paper = (np.concatenate(x) for x in (bl, co, clipped, rr, paper))
    rows = [
        {"stage": "image", "statistic": "edge_blur", "value": float(np.median(bl)), "unit": "px",
         "nominal": None, "note": "median PSF sigma of the dots' edge fit (the pixel excluded)"},
        {"stage": "image", "statistic": "contrast", "value": float(np.median(co)), "unit": "",
         "nominal": None, "note": "median dot depth over the local noise"},
        {"stage": "image", "statistic": "clipped_paper", "value": float(100.0 * clipped.mean()), "unit": "%",
         "nominal": 0.0, "significant": bool(clipped.mean() > 0.01),
         "note": "dots whose surrounding paper reads white (clipped): their edge profile is cut on one side"},
    ]
    un = ~clipped
    if un.sum() >= 10 and np.ptp(rr[un]) > 0.1:
        # inverted paper level (0 = white) against the squared field radius: darkening a unit r^2
        A = np.column_stack([np.ones(un.sum()), rr[un] ** 2])
        c0, c1 = np.linalg.lstsq(A, paper[un], rcond=None)[0]
        resid = paper[un] - A @ [c0, c1]
        se = float(np.sqrt(np.sum(resid**2) / max(un.sum() - 2, 1) / np.sum((rr[un] ** 2 - np.mean(rr[un] ** 2)) ** 2)))
        rows.append({"stage": "image", "statistic": "vignetting", "value": float(c1), "unit": "grey levels",
                     "nominal": 0.0, "significant": bool(c1 > 3.0 * se),
                     "note": "the paper's darkening from the centre to the image corner (unclipped paper)"})
    return rows


def _pose_consistency(imgs: list[_Img], refs: list[_Ref]) -> dict | None:
    """Hand-eye check where the robot's poses were recorded: T_base_target through each image."""
    have = [k for k, im in enumerate(imgs) if im.T_base_flange is not None]
    if len(have) < 3:
        return None
    R_g, t_g, R_t, t_t = [], [], [], []
    T_ct = []
    for k in have:
        T = imgs[k].T_base_flange
        R_g.append(T[:3, :3])
        t_g.append(T[:3, 3])
        # the target pose in the camera from the reference (its dots' camera coordinates)
        P, Q = imgs[k].p_target[imgs[k].ok], refs[k].p_camera[imgs[k].ok]
        R, t, _ = kabsch(Q, P)  # Q ~ R P + t
        T_ct.append(make_T(R, t))
        R_t.append(R)
        t_t.append(T_ct[-1][:3, 3])
    try:
        R_fc, t_fc = cv2.calibrateHandEye(R_g, t_g, R_t, t_t, method=cv2.CALIB_HAND_EYE_PARK)
    except cv2.error:
        return None
    T_fc = make_T(R_fc, np.ravel(t_fc))
    T_bt = [imgs[k].T_base_flange @ T_fc @ T for k, T in zip(have, T_ct)]
    c = np.array([T[:3, 3] for T in T_bt])
    spread = np.linalg.norm(c - np.median(c, axis=0), axis=1)
    return {"n_images": len(have), "T_flange_camera": T_fc.tolist(),
            "target_position_spread_mm": {"rms": _rms(spread), "max": float(spread.max())},
            "per_image_mm": [float(s) for s in spread], "images": [imgs[k].name for k in have]}


def _candidate_rows(ctx: _Context, base: ModelSpec, base_res: dict, floors: dict, stage: str) -> list[dict]:
    rows = []
    n_test = len(base_res[stage])
    for eff in EFFECTS.values():
        if eff.stage != stage:
            continue
        spec = eff.apply(base)
        if spec == base:
            continue
        res = ctx.evaluate(spec)
        g0, g1 = _gaps(base_res)[stage], _gaps(res)[stage]
        e0, e1 = _excess(g0, floors[stage]), _excess(g1, floors[stage])
        k = max(len(eff.params), 1)
        score = n_test * math.log(g0 * g0 / (g1 * g1)) - k * math.log(max(res["n_train"], 2))
        rows.append({"effect": eff.name, "stage": stage, "fits": list(eff.params), "params": dict(res["params"]),
                     "gap_before": g0, "gap_after": g1, "shrink": (1.0 - e1 / e0) if e0 > 0 else 0.0,
                     "score": score, "gaps_after": _gaps(res), "_spec": spec, "_res": res})
    rows.sort(key=lambda r: -r["score"])
    return rows


def diagnose(m: Measured, *, rng: np.random.Generator | None = None, progress: Callable | None = None) -> dict:
    """The diagnosis of a measured folder (see the module notes); a JSON-able dict.

    Parameters
    ----------
    m : Measured
    rng : numpy.random.Generator, optional
        For the synthetic dots of the floors and the blur bias (default seed 0).
    progress : callable, optional
        Called with a short text at each step.

    Returns
    -------
    dict
        ``images`` (per image), ``camera`` (nominal, distortion-only, reference),
        ``depth_models`` (eq 17 and the tilted disc, nominal camera, held out),
        ``stages``, ``first_stage``, ``candidates`` (best first), ``verdict``,
        ``steps`` (the gaps as each verdict effect is added), ``unexplained``
        (per stage), ``pose_consistency`` (with robot poses), ``residuals``
        (for the plots).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    say = progress or (lambda s: None)
    imgs = _images(m)
    folder = m.folder
    say("simulating the extractor at each image's conditions")
    ctx = _Context(imgs, folder.K, m.image_size, rng)
    nominal = ModelSpec()
    ctx.set_reference(nominal)
    nominal_refs = list(ctx.refs)
    floors = _floors(ctx)

    # ---- the centroid stage: the camera
    say("centroid stage: camera candidates")
    steps = []
    spec = nominal
    res = ctx.evaluate(spec)
    steps.append({"added": None, "spec": spec, "res": res})
    cand_rows = []
    verdict = []
    for stage in ("centroid", "area"):
        if stage == "area":
            # the reference: PnP under the camera the centroid stage chose, on all images
            ctx.set_reference(spec)
            ctx.ref_label = "nominal camera" if spec.camera_key == nominal.camera_key else (
                "camera fitted on all images: " + ", ".join(e for e in verdict))
            res = ctx.evaluate(spec)
            steps.append({"added": "(reference: " + ctx.ref_label + ")", "spec": spec, "res": res})
            say("area stage: area candidates")
        first = True
        while True:
            rows = _candidate_rows(ctx, spec, res, floors, stage)
            if first:
                cand_rows += rows
                first = False
            if not rows:
                break
            best = rows[0]
            e0 = _excess(_gaps(res)[stage], floors[stage])
            e1 = _excess(_gaps(best["_res"])[stage], floors[stage])
            if not (best["score"] > 0 and e0 > 0 and (e0 - e1) >= MIN_STEP_SHRINK * e0):
                break
            spec, res = best["_spec"], best["_res"]
            verdict.append(best["effect"])
            steps.append({"added": best["effect"], "spec": spec, "res": res})
    final = res

    # ---- the stage table: the nominal model's gaps, floors, significance
    g_nom = _gaps(steps[0]["res"])
    stages = _image_stage(m, imgs)
    first_stage = next((r["stage"] for r in stages if r.get("significant")), None)
    units = {"centroid": "px", "area": "%", "depth": "mm"}
    unexplained = {}
    for st in ("centroid", "area", "depth"):
        n = len(steps[0]["res"][st])
        ratio, sig = _significant(g_nom[st], floors[st], n)
        stages.append({"stage": st, "chain": "camera", "gap": g_nom[st], "unit": units[st],
                       "noise_floor": floors[st], "ratio": ratio, "significant": sig,
                       "gap_after": _gaps(final)[st]})
        if sig and first_stage is None:
            first_stage = st
        e0, e1 = _excess(g_nom[st], floors[st]), _excess(_gaps(final)[st], floors[st])
        unexplained[st] = (e1 / e0) if e0 > 0 else 0.0
    first_geometric = next((r["stage"] for r in stages if r["stage"] != "image" and r["significant"]), None)

    # ---- the literal tables: PnP per image (nominal, distortion-only, reference); depth models
    say("tables")
    dist_only = replace(nominal, dist_terms=frozenset({"k1", "k2", "p1", "p2"})) if len(imgs) >= 2 else nominal
    cam_d = _fit_camera(dist_only, imgs, [im.ok for im in imgs], folder.K, m.image_size)
    law = _eval_against(ctx, nominal, nominal_refs)
    disc = _eval_against(ctx, replace(nominal, area_model="disc"), nominal_refs)
    images = []
    for k, (im, g) in enumerate(zip(imgs, m.grids)):
        p_nom = grid_pose(im.p_target, im.uv, folder.K, folder.dist, used=im.ok)
        p_d = grid_pose(im.p_target, im.uv, cam_d.K, cam_d.dist, used=im.ok)
        tilt = math.degrees(math.acos(min(1.0, abs(float(p_nom.normal_camera[2])))))
        row = {"image": im.name, "dots_found": int(g.grid.n), "dots_measured": int(im.ok.sum()),
               "rejected": {r: int(sum(1 for x in g.rejected if x == r)) for r in set(g.rejected) if r},
               "depth_mm": float(np.median(p_nom.p_camera[:, 2])), "tilt_deg": tilt,
               "dot_radius_px": float(np.median(np.sqrt(im.area[im.ok & im.small] / math.pi))),
               "edge_blur_px": im.blur, "contrast": im.contrast,
               "pnp_rms_px": {"nominal": p_nom.rms_px, "distortion": p_d.rms_px, "reference": ctx.refs[k].rms_px}}
        for name, r in (("area_law", law), ("disc", disc), ("final", final)):
            e = r["depth"][r["image"] == k]
            row.setdefault("depth_error_mm", {})[name] = {"rms": _rms(e), "mean": float(np.mean(e)) if e.size else
                                                          math.nan}
        images.append(row)

    cand_out = sorted(cand_rows, key=lambda r: -r["score"])
    result = {
        "folder": str(folder.root),
        "grid": {"rows": folder.grid.rows, "cols": folder.grid.cols, "spacing_mm": folder.grid.spacing_mm},
        "image_size": list(m.image_size),
        "n_images": len(imgs),
        "images_without_grid": [{"image": n, "reason": r} for n, r in m.failed],
        "held_out": "leave one image out" if len(imgs) >= 2 else "two folds of alternate dots (one image)",
        "camera": {
            "nominal": {"K": folder.K.tolist(), "dist": folder.dist.tolist()},
            "distortion_only": {"K": cam_d.K.tolist(), "dist": cam_d.dist.tolist(),
                                "note": "k1, k2, p1, p2 fitted on all images with the nominal K held"},
            "reference": {"K": ctx.ref_cam.K.tolist(), "dist": ctx.ref_cam.dist.tolist(), "label": ctx.ref_label},
        },
        "images": images,
        "depth_models": {
            "reference": "PnP, nominal camera",
            "area_law": _model_summary(law),
            "disc": _model_summary(disc),
        },
        "stages": stages,
        "first_stage": first_stage,
        "first_geometric_stage": first_geometric,
        "candidates": [{k: v for k, v in r.items() if not k.startswith("_")} for r in cand_out],
        "verdict": verdict,
        "steps": [{"added": s["added"], **{f"{st}": _gaps(s["res"])[st] for st in ("centroid", "area", "depth")},
                   "depth_relative_pct": 100.0 * _rms(s["res"]["depth"] / s["res"]["z"]),
                   "params": s["res"]["params"]} for s in steps],
        "unexplained": unexplained,
        "noise_floors": floors,
        "pose_consistency": {"nominal": _pose_consistency(imgs, nominal_refs),
                             "reference": _pose_consistency(imgs, ctx.refs)} if len(imgs) >= 3 else None,
        "residuals": _residuals(ctx, steps, imgs),
        "notes": list(folder.notes),
    }
    return result


def _eval_against(ctx: _Context, spec: ModelSpec, refs: list[_Ref]) -> dict:
    """Held-out residuals of ``spec`` against another reference (the nominal PnP for the depth tables)."""
    keep = ctx.refs
    ctx.refs = refs
    try:
        return ctx.evaluate(spec)
    finally:
        ctx.refs = keep


def _model_summary(res: dict) -> dict:
    e = res["depth"]
    return {"depth_rms_mm": _rms(e), "depth_mean_mm": float(np.mean(e)), "depth_rms_pct": 100.0 * _rms(e / res["z"]),
            "area_rms_pct": 100.0 * _rms(res["area"]), "radius_mm": res["params"]["radius_mm"]}


def _residuals(ctx: _Context, steps: list, imgs: list[_Img]) -> dict:
    """Per-dot held-out residuals of the nominal and the final model, for the plots."""
    out = {}
    for label, s in (("nominal", steps[0]), ("final", steps[-1])):
        res = s["res"]
        out[label] = {"area_log": res["area"].tolist(), "depth_mm": res["depth"].tolist(), "z_mm": res["z"].tolist(),
                      "image": res["image"].astype(int).tolist()}
        # centroid residual vectors per image under this model's camera (fitted on the other images)
        vec = []
        for f, (_, te) in enumerate(ctx.folds):
            cam = ctx.camera(s["spec"], f)
            for k, (im, msk) in enumerate(zip(imgs, te)):
                if msk.any():
                    pose = grid_pose(im.p_target, im.uv, cam.K, cam.dist, used=msk)
                    vec += [[float(u), float(v), float(du), float(dv)]
                            for (u, v), (du, dv) in zip(im.uv[msk], pose.residual_uv[msk])]
        out[label]["centroid_uv_duv"] = vec
    # the area residuals' field position (image centre distance), same order as area_log
    W, H = ctx.image_size
    rad = []
    for f, (_, te) in enumerate(ctx.folds):
        for k, (im, msk) in enumerate(zip(imgs, te)):
            sel = msk & im.small
            rad += np.hypot(im.uv[sel, 0] - 0.5 * (W - 1), im.uv[sel, 1] - 0.5 * (H - 1)).tolist()
    out["field_radius_px"] = rad
    return out


# =========================================================================== basecal's own formats
def export_basecal(m: Measured, d: dict, out_dir) -> dict:
    """The folder's camera, target and observations in basecal's formats, where they apply.

    Writes into ``out_dir``:

    ``camera.json``
        ``{"nominal": {...}, "calibrated": {...}}``, each a ``camera`` block of
        ``dataset.json`` (``image_size``, ``K``, ``dist``): the folder's intrinsics
        and the reference camera of the diagnosis.  No ``T_base_camera``: this
        camera rides on the robot; ``T_flange_camera`` (hand-eye) is added when the
        robot's poses were recorded.
    ``target.json``
        A ``target`` block: ``{"shape": "disc", "radius": r, "area_law": {"A0", "z0"}}``
        with ``r`` the printed radius of the verdict's model and eq 17's constant
        (the radius eq 17 fits) at ``z0`` the median reference depth.
    ``observations.json``
        Per image: its copy's path, ``T_base_flange`` (mm, or null),
        ``T_camera_target`` (mm, the reference PnP) and every dot's centre, area
        and whether it was measured.
    ``images/``
        The photographs, copied unchanged.

    Parameters
    ----------
    m : Measured
    d : dict
        :func:`diagnose`'s result.
    out_dir : path-like
        Created when missing.

    Returns
    -------
    dict
        The written paths.
    """
    import shutil

    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    size = [int(m.image_size[0]), int(m.image_size[1])]
    cam = {"nominal": {"image_size": size, "K": m.folder.K.tolist(), "dist": m.folder.dist.tolist()},
           "calibrated": {"image_size": size, "K": d["camera"]["reference"]["K"],
                          "dist": d["camera"]["reference"]["dist"], "note": d["camera"]["reference"]["label"]}}
    pc = (d.get("pose_consistency") or {}).get("reference")
    if pc:
        cam["calibrated"]["T_flange_camera"] = pc["T_flange_camera"]
    steps = d["steps"]
    radius = float(steps[-1]["params"]["radius_mm"])
    r_law = float(d["depth_models"]["area_law"]["radius_mm"])
    K = np.asarray(d["camera"]["nominal"]["K"])
    z0 = float(np.median([i["depth_mm"] for i in d["images"]]))
    target = {"shape": "disc", "radius": radius,
              "area_law": {"A0": math.pi * K[0, 0] * K[1, 1] * r_law**2 / z0**2, "z0": z0},
              "note": "radius: the printed dot's, by the verdict's model; area_law: eq 17's constant (the radius eq 17 "
                      "fits), for a disc facing the camera at z0"}
    obs = []
    for g, im in zip(m.grids, m.images):
        dst = out / "images" / Path(im.name).name
        shutil.copyfile(im.path, dst)
        pose = grid_pose(g.points_target(), g.centroid_uv, np.asarray(d["camera"]["reference"]["K"]),
                         np.asarray(d["camera"]["reference"]["dist"]), used=g.ok)
        obs.append({"image": f"images/{dst.name}",
                    "T_base_flange": im.T_base_flange.tolist() if im.T_base_flange is not None else None,
                    "T_camera_target": pose.T_camera_target.tolist(),
                    "dots": {"uv": np.round(g.centroid_uv, 4).tolist(),
                             "area_px2": [None if not np.isfinite(a) else round(float(a), 4) for a in g.area_px2],
                             "measured": g.ok.tolist()}})
    paths = {"camera": out / "camera.json", "target": out / "target.json", "observations": out / "observations.json"}
    grid = {"rows": m.folder.grid.rows, "cols": m.folder.grid.cols, "spacing_mm": m.folder.grid.spacing_mm}
    for key, obj in (("camera", cam), ("target", target), ("observations", {"grid": grid, "images": obs})):
        paths[key].write_text(json.dumps(obj, indent=1, allow_nan=False) + "\n")
    paths["images"] = out / "images"
    return paths
