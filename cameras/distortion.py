"""OpenCV lens distortion: distort and undistort pixels, project with distortion.

``dist`` is OpenCV's coefficient vector
``[k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tau_x, tau_y]]]]]``
with 4, 5, 8, 12 or 14 entries (radial, tangential, rational, thin prism,
tilted sensor). ``None``, an empty vector or all zeros mean an ideal pinhole.
Pixels follow OpenCV (centre of the top-left pixel at (0, 0)); *ideal* pixels
are those an ideal pinhole with the same ``K`` would see, i.e.
``K @ [x, y, 1]`` for normalised coordinates ``(x, y) = (X / Z, Y / Z)``.

OpenCV's distortion model has no skew, so ``K[0, 1]`` must be 0 here.

Undistortion inverts the model: OpenCV's fixed-point iteration
(``cv2.undistortPointsIter``, or ``cv2.undistortPoints`` with criteria on
OpenCV >= 5) with tight criteria, then a few Newton steps using the exact
Jacobian from ``cv2.projectPoints``, so the round trip is accurate to
~1e-10 px wherever the distortion is invertible. Points where it is not (the
model folds over, far outside a calibrated image) are refused.
"""

from __future__ import annotations

import cv2
import numpy as np

from .pinhole import _check_in_front, _out, _points, check_K

__all__ = [
    "DIST_COUNTS",
    "UNDISTORT_TOL_PX",
    "check_dist",
    "is_ideal",
    "project_distorted",
    "distort_pixels",
    "undistort_pixels",
    "undistort_to_normalized",
]

#: Numbers of coefficients OpenCV accepts.
DIST_COUNTS = (4, 5, 8, 12, 14)
#: Largest re-distortion error (px) accepted for an undistorted point.
UNDISTORT_TOL_PX = 1e-6
_CV_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
_NEWTON_STEPS = 4
_ZERO3 = np.zeros(3)


def check_dist(dist: np.ndarray | None) -> np.ndarray | None:
    """Validate distortion coefficients.

    Parameters
    ----------
    dist : (n,) float or None
        OpenCV coefficients, ``n`` in (4, 5, 8, 12, 14); ``None`` or empty: ideal pinhole.

    Returns
    -------
    dist : (n,) float64, or None when the camera is an ideal pinhole (all zeros).

    Raises
    ------
    ValueError
        On a wrong count or non-finite values.
    """
    if dist is None:
        return None
    d = np.asarray(dist, dtype=float).ravel()
    if d.size == 0:
        return None
    if d.size not in DIST_COUNTS:
        raise ValueError(
            f"dist must have 4, 5, 8, 12 or 14 OpenCV coefficients [k1, k2, p1, p2, k3, ...], got {d.size}; "
            f"pad with zeros to the next valid length"
        )
    if not np.all(np.isfinite(d)):
        raise ValueError(f"dist contains NaN or infinity: {d.tolist()}")
    return None if not np.any(d) else d


def is_ideal(dist: np.ndarray | None) -> bool:
    """True when ``dist`` describes an ideal pinhole (None, empty or all zeros)."""
    return check_dist(dist) is None


def _project_normalized(K: np.ndarray, d: np.ndarray, xy: np.ndarray, jacobian: bool = False):
    """Distorted pixels of normalised coordinates (N, 2); optionally d(uv)/d(xy) (N, 2, 2)."""
    obj = np.ascontiguousarray(np.column_stack([xy, np.ones(len(xy))]))
    uv, J = cv2.projectPoints(obj, _ZERO3, _ZERO3, K, d)
    uv = uv.reshape(-1, 2)
    if not jacobian:
        return uv
    # with rvec = tvec = 0, d(uv)/d(tvec) == d(uv)/d(point): columns 3, 4 are d/dx, d/dy at z = 1
    return uv, J[:, 3:5].reshape(-1, 2, 2)


def project_distorted(K: np.ndarray, dist: np.ndarray | None, p_camera: np.ndarray) -> np.ndarray:
    """Project camera-frame points through the distorted camera (``cv2.projectPoints``).

    Parameters
    ----------
    K : (3, 3) float, px
        Zero-skew OpenCV camera matrix.
    dist : (n,) float or None
        OpenCV distortion coefficients.
    p_camera : (N, 3) or (3,) float, mm, camera frame
        Points with ``z > 0``.

    Returns
    -------
    uv : (N, 2) or (2,) float, px
        Distorted pixel coordinates.
    """
    K = check_K(K, allow_skew=False)
    d = check_dist(dist)
    p, single = _points(p_camera, 3, "p_camera")
    _check_in_front(p[:, 2])
    xy = p[:, :2] / p[:, 2:3]
    if d is None:
        uv = xy * K[[0, 1], [0, 1]] + K[:2, 2]
    else:
        uv = _project_normalized(K, d, xy)
    return _out(uv, single)


def distort_pixels(K: np.ndarray, dist: np.ndarray | None, uv_ideal: np.ndarray) -> np.ndarray:
    """Apply the lens distortion to ideal pinhole pixels.

    Parameters
    ----------
    K : (3, 3) float, px
    dist : (n,) float or None
    uv_ideal : (N, 2) or (2,) float, px
        Pixels of an ideal pinhole camera with matrix ``K``.

    Returns
    -------
    uv_distorted : (N, 2) or (2,) float, px
    """
    K = check_K(K, allow_skew=False)
    d = check_dist(dist)
    uv, single = _points(uv_ideal, 2, "uv_ideal")
    if d is None:
        return _out(uv.copy(), single)
    xy = (uv - K[:2, 2]) / K[[0, 1], [0, 1]]
    return _out(_project_normalized(K, d, xy), single)


def _undistort_normalized(K: np.ndarray, d: np.ndarray, uv: np.ndarray, tol_px: float, strict: bool) -> np.ndarray:
    src = np.ascontiguousarray(uv.reshape(-1, 1, 2))
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
        xy = cv2.undistortPointsIter(src, K, d, None, None, _CV_CRITERIA)
    else:  # OpenCV >= 5: undistortPoints takes the criteria
        xy = cv2.undistortPoints(src, K, d, None, None, criteria=_CV_CRITERIA)
    xy = xy.reshape(-1, 2).astype(float)
    # Newton polish on the exact forward model
    for _ in range(_NEWTON_STEPS):
        uv_hat, J = _project_normalized(K, d, xy, jacobian=True)
        r = uv_hat - uv
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        ok = np.abs(det) > 1e-300
        step = np.zeros_like(xy)
        step[ok] = np.linalg.solve(J[ok], r[ok][..., None])[..., 0]
        xy = xy - step
    err = np.linalg.norm(_project_normalized(K, d, xy) - uv, axis=1)
    bad = ~(err <= tol_px)
    if np.any(bad):
        if strict:
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"undistortion failed for {int(bad.sum())} of {len(uv)} pixel(s) (first: index {i}, "
                f"uv = {uv[i].tolist()}, re-distortion error {err[i]:.3g} px > {tol_px:.3g} px): the "
                f"distortion model is not invertible there (usually far outside the calibrated image "
                f"area); drop those pixels, or pass strict=False to get NaN for them"
            )
        xy[bad] = np.nan
    return xy


def undistort_to_normalized(
    K: np.ndarray,
    dist: np.ndarray | None,
    uv: np.ndarray,
    tol_px: float = UNDISTORT_TOL_PX,
    strict: bool = True,
) -> np.ndarray:
    """Normalised image coordinates ``(X / Z, Y / Z)`` of distorted pixels.

    Parameters
    ----------
    K : (3, 3) float, px
    dist : (n,) float or None
    uv : (N, 2) or (2,) float, px
        Distorted (observed) pixel coordinates.
    tol_px : float, px
        Largest accepted re-distortion error.
    strict : bool
        True: raise ``ValueError`` for pixels that cannot be undistorted to ``tol_px``;
        False: return NaN for them.

    Returns
    -------
    xy : (N, 2) or (2,) float, dimensionless, camera frame at ``z = 1``
    """
    K = check_K(K, allow_skew=False)
    d = check_dist(dist)
    uv2, single = _points(uv, 2, "uv")
    if d is None:
        xy = (uv2 - K[:2, 2]) / K[[0, 1], [0, 1]]
    else:
        xy = _undistort_normalized(K, d, uv2, tol_px, strict)
    return _out(xy, single)


def undistort_pixels(
    K: np.ndarray,
    dist: np.ndarray | None,
    uv_distorted: np.ndarray,
    tol_px: float = UNDISTORT_TOL_PX,
    strict: bool = True,
) -> np.ndarray:
    """Remove the lens distortion: ideal pinhole pixels (same ``K``) of observed pixels.

    Inverse of :func:`distort_pixels`.

    Parameters
    ----------
    K : (3, 3) float, px
    dist : (n,) float or None
    uv_distorted : (N, 2) or (2,) float, px
    tol_px : float, px
        Largest accepted re-distortion error.
    strict : bool
        See :func:`undistort_to_normalized`.

    Returns
    -------
    uv_ideal : (N, 2) or (2,) float, px
    """
    K = check_K(K, allow_skew=False)
    xy = undistort_to_normalized(K, dist, uv_distorted, tol_px=tol_px, strict=strict)
    return xy * K[[0, 1], [0, 1]] + K[:2, 2]
