"""Plausibility bounds of a dataset, stated in one place.

A manifest can hold numbers that are finite and well-typed and still absurd:
a camera 1e308 mm away, a focal length of 1e-6 px, joints written in degrees.
Such numbers do not fail loudly downstream; they make an SVD spin for minutes,
lose a sensor silently or print overflow warnings. :mod:`pipeline.io.dataset`
refuses them at load time with the field's path and the bound below, so that
``basecal run``, ``validate``, ``import``, ``replan`` and ``report`` all
refuse the same inputs.

The bounds are deliberately wide: they separate physically possible rigs from
typing mistakes and unit mix-ups, not good calibrations from bad ones.

Every function here is pure: arrays in, a reason (a string saying what is
wrong and what would be accepted) or None out. The caller names the file and
the field.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "WORKSPACE_MM",
    "MAX_IMAGE_SIDE_PX",
    "MAX_IMAGE_PIXELS",
    "FOCAL_MIN_REL",
    "FOCAL_MAX_REL",
    "ASPECT_MAX",
    "PRINCIPAL_POINT_MARGIN_REL",
    "SKEW_MAX_REL",
    "DIST_COEFF_MAX",
    "DIST_SAMPLES",
    "DIST_ROUND_TRIP_PX",
    "JOINT_MAX_RAD",
    "JOINT_LIMIT_MARGIN",
    "PIXEL_STD_MAX_PX",
    "JOINT_STD_MAX_RAD",
    "TARGET_RADIUS_MAX_MM",
    "AREA_LAW_RADIUS_RATIO_MAX",
    "MAX_FRAMES",
    "MAX_POINT_INDEX",
    "MAX_MANIFEST_BYTES",
    "image_file_max_bytes",
    "image_size_problem",
    "intrinsics_problem",
    "distortion_problem",
    "translation_problem",
    "length_problem",
    "area_law_problem",
    "joint_bounds",
    "joint_problem",
]

#: Every translation (``T_base_camera``, ``T_base_link0``, ``T_flange_tool``),
#: grid point, DH length and the camera's depth scale lie within this distance
#: of the base, mm (10 m: a large industrial cell).
WORKSPACE_MM = 10_000.0

#: Largest accepted image side, px, and image area, px (100 megapixels).
MAX_IMAGE_SIDE_PX = 20_000
MAX_IMAGE_PIXELS = 100_000_000

#: Focal lengths ``fx``, ``fy`` relative to the longer image side: 0.05 is a
#: 170 degree fisheye, 100 a 0.6 degree telephoto.
FOCAL_MIN_REL = 0.05
FOCAL_MAX_REL = 100.0
#: Largest pixel aspect ratio ``max(fx / fy, fy / fx)``.
ASPECT_MAX = 10.0
#: The principal point lies within the image extended by this fraction of its
#: size on every side.
PRINCIPAL_POINT_MARGIN_REL = 0.5
#: Largest skew ``|K[0, 1]|`` relative to ``fx`` (axes at least 84 degrees apart).
SKEW_MAX_REL = 0.1

#: Largest magnitude of any OpenCV distortion coefficient.
DIST_COEFF_MAX = 1000.0
#: Pixels a side of the grid of image points (corners and edges included) at
#: which the distortion must be invertible by OpenCV.
DIST_SAMPLES = 9
#: Largest re-distortion error of an undistorted sample point, px.
DIST_ROUND_TRIP_PX = 0.05

#: Revolute joints without stated limits read within ``[-2 pi, 2 pi]`` rad
#: (a reading in degrees is refused).
JOINT_MAX_RAD = 2.0 * math.pi
#: Readings may exceed stated limits by this much (encoder noise at a limit):
#: rad for revolute joints, mm (times 1000) for prismatic ones.
JOINT_LIMIT_MARGIN = 0.05

#: Largest noise figures: a centroid one-sigma, px, and an encoder one-sigma, rad.
PIXEL_STD_MAX_PX = 50.0
JOINT_STD_MAX_RAD = 0.5

#: Largest target radius, mm.
TARGET_RADIUS_MAX_MM = 1000.0
#: ``target.area_law`` and ``target.radius`` must agree on the target's size
#: within this factor (a radius typed 10x too large is refused).
AREA_LAW_RADIUS_RATIO_MAX = 2.0

#: Frames a dataset may hold unless the caller raises the cap (``--max-frames``).
MAX_FRAMES = 50_000
#: Largest grid-point index.
MAX_POINT_INDEX = 2**31 - 1
#: Largest ``dataset.json`` read, bytes (256 MiB: about 500,000 frames).
MAX_MANIFEST_BYTES = 256 * 2**20


def image_file_max_bytes(image_size: tuple[int, int]) -> int:
    """Largest image file accepted for an image of ``image_size`` (width, height), bytes.

    Eight bytes a pixel (an uncompressed 16-bit RGBA TIFF) plus 16 MiB of
    headers and metadata: a file beyond it is not an image of that size.
    """
    w, h = image_size
    return 8 * int(w) * int(h) + 16 * 2**20


def image_size_problem(width: int, height: int) -> str | None:
    """Why ``[width, height]`` is not a plausible image size, or None."""
    if width > MAX_IMAGE_SIDE_PX or height > MAX_IMAGE_SIDE_PX or width * height > MAX_IMAGE_PIXELS:
        return (f"{width}x{height} px is beyond the largest accepted image ({MAX_IMAGE_SIDE_PX} px a side, "
                f"{MAX_IMAGE_PIXELS // 10**6} megapixels)")
    return None


def intrinsics_problem(K: np.ndarray, image_size: tuple[int, int]) -> str | None:
    """Why a camera matrix is implausible for its image size, or None.

    Parameters
    ----------
    K : (3, 3) float, px
        Already known to have the shape ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
    image_size : (int, int)
        ``(width, height)``, px.
    """
    w, h = image_size
    side = float(max(w, h))
    fx, fy, s, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 1]), float(K[0, 2]), float(K[1, 2])
    lo, hi = FOCAL_MIN_REL * side, FOCAL_MAX_REL * side
    for name, f in (("fx", fx), ("fy", fy)):
        if not lo <= f <= hi:
            return (f"{name} = {f:.6g} px is implausible for a {w}x{h} image; expected {lo:g} to {hi:g} px "
                    f"({FOCAL_MIN_REL:g} to {FOCAL_MAX_REL:g} times the longer side)")
    if max(fx / fy, fy / fx) > ASPECT_MAX:
        return f"fx / fy = {fx / fy:.4g}: pixel aspect ratio beyond {ASPECT_MAX:g}"
    m = PRINCIPAL_POINT_MARGIN_REL
    for name, c, n in (("cx", cx, w), ("cy", cy, h)):
        if not -m * n <= c <= (1 + m) * n:
            return (f"{name} = {c:.6g} px is far outside the {w}x{h} image; expected {-m * n:g} to "
                    f"{(1 + m) * n:g} px")
    if abs(s) > SKEW_MAX_REL * fx:
        return f"skew K[0][1] = {s:.6g} px is implausible; expected |skew| <= {SKEW_MAX_REL:g} fx = {SKEW_MAX_REL * fx:.4g} px"
    return None


def _sample_pixels(image_size: tuple[int, int], n: int) -> np.ndarray:
    w, h = image_size
    u = np.linspace(-0.5, w - 0.5, n)
    v = np.linspace(-0.5, h - 0.5, n)
    uu, vv = np.meshgrid(u, v)  # (n, n): rows of constant v
    return np.column_stack([uu.ravel(), vv.ravel()])


def distortion_problem(K: np.ndarray, dist: np.ndarray, image_size: tuple[int, int]) -> str | None:
    """Why OpenCV distortion coefficients are implausible over the image, or None.

    Each coefficient is within ``DIST_COEFF_MAX``, and OpenCV's undistortion
    (``cameras.distortion.undistort_to_normalized``) inverts the model at a
    ``DIST_SAMPLES`` x ``DIST_SAMPLES`` grid of pixels covering the image,
    corners included, to ``DIST_ROUND_TRIP_PX``, without folding the image
    over (neighbouring pixels stay in order).

    Parameters
    ----------
    K : (3, 3) float, px
    dist : (k,) float
    image_size : (int, int)
        ``(width, height)``, px.
    """
    d = np.asarray(dist, float)
    if not np.any(d):
        return None
    big = np.flatnonzero(np.abs(d) > DIST_COEFF_MAX)
    if big.size:
        i = int(big[0])
        return (f"coefficient [{i}] = {d[i]:.6g} is beyond {DIST_COEFF_MAX:g}; OpenCV cannot invert such a "
                "model (expected the coefficients of a real lens, typically |k| < 10)")
    from cameras.distortion import undistort_to_normalized

    K0 = np.array(K, float)
    K0[0, 1] = 0.0  # the distortion model is checked without skew
    uv = _sample_pixels(image_size, DIST_SAMPLES)
    with np.errstate(all="ignore"):
        try:
            xy = undistort_to_normalized(K0, d, uv, tol_px=DIST_ROUND_TRIP_PX, strict=False)
        except (ValueError, np.linalg.LinAlgError) as exc:
            return f"OpenCV cannot invert this distortion model ({exc})"
    bad = ~np.all(np.isfinite(xy), axis=1)
    if bad.any():
        u, v = uv[int(np.flatnonzero(bad)[0])]
        return (f"OpenCV cannot invert this distortion model over the image (no undistorted point for pixel "
                f"({u:g}, {v:g}) to {DIST_ROUND_TRIP_PX:g} px); expected coefficients valid over the whole image")
    g = xy.reshape(DIST_SAMPLES, DIST_SAMPLES, 2)
    if not (np.all(np.diff(g[:, :, 0], axis=1) > 0) and np.all(np.diff(g[:, :, 1], axis=0) > 0)):
        return "the distortion model folds the image over (not one-to-one within the image); expected a real lens"
    return None


def translation_problem(t: np.ndarray) -> str | None:
    """Why a translation (mm) is implausible (beyond ``WORKSPACE_MM`` from the origin), or None."""
    t = np.asarray(t, float)
    with np.errstate(over="ignore", invalid="ignore"):
        n = float(np.linalg.norm(t))
    if not n <= WORKSPACE_MM:
        size = f"{n:.6g} mm" if np.isfinite(n) else f"a component of {float(np.abs(t).max()):.6g} mm"
        return (f"translation of {size} is beyond the workspace bound of {WORKSPACE_MM:g} mm from the base "
                "(lengths are mm: a value in metres, or a typing mistake?)")
    return None


def length_problem(x: float, limit: float = WORKSPACE_MM) -> str | None:
    """Why a length (mm) is implausible (``|x| > limit``), or None."""
    if not abs(float(x)) <= limit:
        return f"{float(x):.6g} mm is beyond the bound of {limit:g} mm (lengths are mm)"
    return None


def area_law_problem(K: np.ndarray, shape: str, radius: float, A0: float, z0: float) -> str | None:
    """Why ``target.area_law`` and ``target.radius`` disagree on the target's size, or None.

    The area law ``A0`` px² at ``z0`` mm implies a radius (``A0 = pi fx fy
    R² / (z0² - R²)`` for a sphere, ``pi fx fy R² / z0²`` for a disc); it must
    be within ``AREA_LAW_RADIUS_RATIO_MAX`` of ``radius``.
    """
    ff = float(K[0, 0] * K[1, 1])
    implied = z0 * math.sqrt(A0 / (math.pi * ff + A0)) if shape == "sphere" else z0 * math.sqrt(A0 / (math.pi * ff))
    ratio = max(implied / radius, radius / implied)
    if ratio > AREA_LAW_RADIUS_RATIO_MAX:
        return (f"target.radius = {radius:g} mm disagrees with target.area_law (A0 = {A0:.6g} px² at z0 = {z0:g} mm "
                f"implies a {implied:.4g} mm {shape} with camera.K): one of them is wrong (accepted: within a "
                f"factor {AREA_LAW_RADIUS_RATIO_MAX:g})")
    return None


def joint_bounds(types: list[str], limits: np.ndarray | None) -> np.ndarray:
    """Accepted ``[lower, upper]`` of each joint's reading.

    Parameters
    ----------
    types : list of {"revolute", "continuous", "prismatic"}
        One a joint.
    limits : (n, 2) float or None
        Stated limits (rad, or mm for prismatic joints; ``±inf`` where none).

    Returns
    -------
    (n, 2) float
        Stated limits widened by ``JOINT_LIMIT_MARGIN`` (mm: times 1000), else
        ``±JOINT_MAX_RAD`` (revolute, continuous) or ``±WORKSPACE_MM`` (prismatic).
    """
    n = len(types)
    out = np.empty((n, 2))
    for j, kind in enumerate(types):
        default = WORKSPACE_MM if kind == "prismatic" else JOINT_MAX_RAD
        margin = JOINT_LIMIT_MARGIN * (1000.0 if kind == "prismatic" else 1.0)
        lo, hi = (-np.inf, np.inf) if limits is None or kind == "continuous" else limits[j]
        out[j] = [lo - margin if np.isfinite(lo) else -default, hi + margin if np.isfinite(hi) else default]
    return out


def joint_problem(q: np.ndarray, bounds: np.ndarray, source: str) -> tuple[int, str] | None:
    """The first joint reading outside its bounds: ``(joint index, reason)``, or None.

    Parameters
    ----------
    q : (n,) float
        Readings, rad (mm for prismatic joints).
    bounds : (n, 2) float
        From :func:`joint_bounds`.
    source : str
        Where the bounds come from, for the message (``"robot.joint_limits"``).
    """
    out = np.flatnonzero((q < bounds[:, 0]) | (q > bounds[:, 1]))
    if out.size == 0:
        return None
    j = int(out[0])
    hint = " (radians expected: degrees?)" if abs(q[j]) > JOINT_MAX_RAD and abs(q[j]) <= 360.0 else ""
    return j, (f"joint {j + 1} reads {float(q[j]):.6g}, outside its accepted range [{bounds[j, 0]:.6g}, "
               f"{bounds[j, 1]:.6g}] ({source}){hint}")
