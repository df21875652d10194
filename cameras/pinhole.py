"""Ideal pinhole camera (OpenCV convention) and the paper's camera model (eqs 9-13).

OpenCV model
------------
Pixel coordinates ``(u, v)``: u right, v down, the centre of the top-left pixel
at ``(0, 0)``. A point ``p_camera = (x, y, z)`` of the optical frame (x right,
y down, z along the optical axis, mm) projects to::

    [u, v, 1]^T ~ K @ [x, y, z]^T,   u = fx x / z + s y / z + cx,  v = fy y / z + cy

(``s = K[0, 1]`` is the skew; 0 for every real camera here).

The paper's model and its exact correspondence with OpenCV
----------------------------------------------------------
The paper (section 3.2) writes the image point in its own image frame ``E_v``::

    p_v = f_c / z_c * diag(alpha1, alpha2) @ [[0, -1], [1, 0]] @ [x_c, y_c]     (eq 9)

so ``x_v = -alpha1 f_c y_c / z_c`` and ``y_v = alpha2 f_c x_c / z_c``. Comparing
with ``u - cx = fx x_c / z_c`` and ``v - cy = fy y_c / z_c`` (zero skew):

* ``E_v`` is centred on the principal point and rotated by 90 degrees from
  OpenCV's pixel axes: ``x_v`` points **up** the image (along ``-v``) and
  ``y_v`` points **right** (along ``+u``)::

      x_v = cy - v,   y_v = u - cx        <=>      u = cx + y_v,   v = cy - x_v

  (:func:`pixels_to_paper_image`, :func:`paper_image_to_pixels`). As a 3-D
  frame, ``E_v`` is the camera frame rotated by +90 degrees about the optical
  axis: ``x_v = -y_c``, ``y_v = x_c``, ``z_v = z_c``.
* ``alpha1`` scales the paper's ``x_v``, which is the camera's ``-y`` axis,
  so ``alpha1 = fy / f_c`` and ``alpha2 = fx / f_c`` (note the swap). Only
  the products ``alpha1 f_c = fy`` and ``alpha2 f_c = fx`` are observable:
  ``f_c`` (mm) is a free choice of the physical focal length.

Under (A1) (camera z-axis parallel or anti-parallel to the base z-axis) the
rotation of the base in the camera frame ``R_cb = R_bc^T`` is block diagonal::

    R_cb = [[Rot2(phi_c) @ diag(1, s), 0],
            [0,                        s]],      s = z_sign = +1 or -1

``phi_c`` is the angle of the base x-axis in the camera's x-y plane, measured
from ``x_c`` towards ``y_c``. For the parallel case (``s = +1``)
``R_bc = Rz(-phi_c)``; for the anti-parallel case (``s = -1``, a camera
looking *down* the base z axis, e.g. ``T_base_camera = diag(1, -1, -1)`` at a
height) ``R_bc = Rz(phi_c) @ Rx(pi)``. Substituting eq 7-8 into eq 9 gives eq 10::

    p_v = K_v @ (pbar_b - pbar_bc),     z_c = s * (z_b - z_bc),
    K_v = f_c / z_c * [[0, -alpha1], [alpha2, 0]] @ Rot2(phi_c) @ diag(1, s)

For ``s = +1`` this is exactly the paper's eq 11. For ``s = -1`` the 2-D
mapping base -> camera is a *reflection*, which eq 11 (a rotation times
positive scales) cannot represent with ``alpha1, alpha2 > 0``; the extra
factor ``diag(1, -1)`` is needed (equivalently: eq 11 with ``alpha1 -> -alpha1``
and ``phi_c -> -phi_c``). The paper's eq 12 (``z_c = z_b + z_bc``) is a
sign-loose statement of ``z_c = s (z_b - z_bc)``; this module uses the latter.
``pbar_bc`` is the (x, y) of the camera centre in the base frame; eq 13 is the
special case ``pbar_bc = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .transforms import check_rigid, make_T

__all__ = [
    "DEFAULT_FOCAL_LENGTH_MM",
    "A1_TOL_RAD",
    "check_K",
    "project",
    "unproject",
    "bearings",
    "PaperCamera",
    "paper_Kv",
    "paper_camera_from_opencv",
    "opencv_from_paper",
    "project_paper",
    "unproject_paper",
    "paper_image_to_pixels",
    "pixels_to_paper_image",
]

#: Default physical focal length (mm) used to split ``fx`` into ``alpha2 * f_c``.
DEFAULT_FOCAL_LENGTH_MM = 8.0
#: Default tolerance (rad) on the tilt between the camera and base z axes for (A1).
A1_TOL_RAD = 1e-6


# --------------------------------------------------------------------------- helpers
def check_K(K: np.ndarray, allow_skew: bool = True) -> np.ndarray:
    """Return ``K`` as a (3, 3) float64 array or raise ``ValueError`` saying what is wrong.

    Parameters
    ----------
    K : (3, 3) float, px
        OpenCV camera matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
    allow_skew : bool
        If False, a non-zero ``K[0, 1]`` is refused.
    """
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise ValueError(f"K must be the 3x3 OpenCV camera matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("K contains NaN or infinity")
    if not np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0, atol=1e-12) or abs(K[1, 0]) > 1e-12:
        raise ValueError(f"K must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K must have positive focal lengths fx, fy (px), got fx={K[0, 0]}, fy={K[1, 1]}")
    if not allow_skew and K[0, 1] != 0.0:
        raise ValueError(f"K must have zero skew K[0, 1] for this model, got {K[0, 1]}")
    return K


def _points(p: np.ndarray, dim: int, name: str) -> tuple[np.ndarray, bool]:
    """(N, dim) float view of ``p`` and whether a single (dim,) point was given."""
    p = np.asarray(p, dtype=float)
    single = p.ndim == 1
    p2 = p.reshape(1, dim) if single and p.shape == (dim,) else p
    if p2.ndim != 2 or p2.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}) or ({dim},), got {p.shape}")
    return p2, single


def _out(x: np.ndarray, single: bool) -> np.ndarray:
    return x[0] if single else x


def _check_in_front(z: np.ndarray, name: str = "p_camera") -> None:
    bad = ~(z > 0)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name}: {int(bad.sum())} point(s) are not in front of the camera (z <= 0 or NaN), "
            f"first at index {i} with z = {z[i]!r} mm; only points with z > 0 can be imaged"
        )


# --------------------------------------------------------------------------- OpenCV pinhole
def project(K: np.ndarray, p_camera: np.ndarray) -> np.ndarray:
    """Project camera-frame points with an ideal pinhole.

    Parameters
    ----------
    K : (3, 3) float, px
        OpenCV camera matrix.
    p_camera : (N, 3) or (3,) float, mm, camera frame
        Points; every ``z`` must be > 0.

    Returns
    -------
    uv : (N, 2) or (2,) float, px
        Pixel coordinates (OpenCV: centre of the top-left pixel at (0, 0)).

    Raises
    ------
    ValueError
        If a point has ``z <= 0``.
    """
    K = check_K(K)
    p, single = _points(p_camera, 3, "p_camera")
    _check_in_front(p[:, 2])
    h = p @ K.T
    return _out(h[:, :2] / h[:, 2:3], single)


def unproject(K: np.ndarray, uv: np.ndarray, z: np.ndarray | float) -> np.ndarray:
    """Back-project pixels to the points at depth ``z`` along the optical axis.

    Parameters
    ----------
    K : (3, 3) float, px
    uv : (N, 2) or (2,) float, px
    z : float or (N,) float, mm
        Depth (the camera-frame ``z`` coordinate, not the range), > 0.

    Returns
    -------
    p_camera : (N, 3) or (3,) float, mm, camera frame
        ``p_camera[:, 2] == z``.
    """
    K = check_K(K)
    uv, single = _points(uv, 2, "uv")
    z = np.broadcast_to(np.asarray(z, dtype=float), (uv.shape[0],))
    _check_in_front(z, "z")
    rays = np.linalg.solve(K, np.column_stack([uv, np.ones(len(uv))]).T).T  # z component == 1
    return _out(rays * z[:, None], single)


def bearings(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Unit viewing rays of pixels.

    Parameters
    ----------
    K : (3, 3) float, px
    uv : (N, 2) or (2,) float, px

    Returns
    -------
    b : (N, 3) or (3,) float, unit, camera frame
        Direction from the camera centre through each pixel, ``b[:, 2] > 0``.
    """
    p = unproject(K, uv, 1.0)
    return p / np.linalg.norm(p, axis=-1, keepdims=True)


# --------------------------------------------------------------------------- the paper's model
@dataclass(frozen=True)
class PaperCamera:
    """The paper's camera parameters (eqs 9-11).

    Attributes
    ----------
    f_c : float, mm
        Physical focal length (a free choice: only ``alpha * f_c`` is observable).
    alpha1 : float, px/mm
        Scale of the paper's image axis ``x_v`` (the camera's ``-y``): ``alpha1 = fy / f_c``.
    alpha2 : float, px/mm
        Scale of ``y_v`` (the camera's ``+x``): ``alpha2 = fx / f_c``.
    phi_c : float, rad
        Angle of the base x-axis in the camera x-y plane, from ``x_c`` towards ``y_c``.
    z_sign : int
        +1 when the camera z-axis is parallel to the base z-axis (eq 11 as printed),
        -1 when anti-parallel (camera looking down the base z axis).
    """

    f_c: float
    alpha1: float
    alpha2: float
    phi_c: float
    z_sign: int = 1

    def __post_init__(self) -> None:
        if not (self.f_c > 0 and self.alpha1 > 0 and self.alpha2 > 0):
            raise ValueError(
                f"PaperCamera needs f_c > 0 (mm) and alpha1, alpha2 > 0 (px/mm), "
                f"got f_c={self.f_c}, alpha1={self.alpha1}, alpha2={self.alpha2}"
            )
        if self.z_sign not in (1, -1):
            raise ValueError(f"PaperCamera.z_sign must be +1 (parallel) or -1 (anti-parallel), got {self.z_sign}")
        if not np.isfinite(self.phi_c):
            raise ValueError(f"PaperCamera.phi_c must be finite, got {self.phi_c}")

    @property
    def R_base_camera(self) -> np.ndarray:
        """(3, 3) rotation ``R_bc`` implied by ``phi_c`` and ``z_sign`` (see module docstring)."""
        c, s = np.cos(self.phi_c), np.sin(self.phi_c)
        R_cb = np.zeros((3, 3))
        R_cb[:2, :2] = np.array([[c, -s], [s, c]]) @ np.diag([1.0, float(self.z_sign)])
        R_cb[2, 2] = float(self.z_sign)
        return R_cb.T


def _rot2(phi: float) -> np.ndarray:
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s], [s, c]])


def paper_Kv(cam: PaperCamera, z_c: np.ndarray | float) -> np.ndarray:
    """The paper's image Jacobian ``K_v`` (eq 11) at depth ``z_c``.

    ``K_v = f_c / z_c * [[0, -alpha1], [alpha2, 0]] @ Rot2(phi_c) @ diag(1, z_sign)``;
    for ``z_sign = +1`` this is eq 11 exactly.

    Parameters
    ----------
    cam : PaperCamera
    z_c : float or (N,) float, mm
        Depth of the point along the optical axis, > 0.

    Returns
    -------
    K_v : (2, 2) or (N, 2, 2) float, px/mm
        Maps ``pbar_b - pbar_bc`` (mm, base x-y) to ``p_v`` (px, paper image frame).
    """
    z = np.asarray(z_c, dtype=float)
    _check_in_front(np.atleast_1d(z), "z_c")
    A = np.array([[0.0, -cam.alpha1], [cam.alpha2, 0.0]]) @ _rot2(cam.phi_c) @ np.diag([1.0, float(cam.z_sign)])
    return (cam.f_c / z)[..., None, None] * A


def paper_camera_from_opencv(
    K: np.ndarray,
    T_base_camera: np.ndarray,
    f_c: float = DEFAULT_FOCAL_LENGTH_MM,
    a1_tol: float = A1_TOL_RAD,
) -> PaperCamera:
    """The paper's camera parameters of an OpenCV camera mounted at ``T_base_camera``.

    Parameters
    ----------
    K : (3, 3) float, px
        Zero-skew OpenCV camera matrix.
    T_base_camera : (4, 4) float
        Pose of the camera (optical frame) in the base frame, mm.
    f_c : float, mm
        Physical focal length to use (free: ``alpha1 = fy / f_c``, ``alpha2 = fx / f_c``).
    a1_tol : float, rad
        Largest accepted angle between the camera z-axis and the (signed) base z-axis.

    Returns
    -------
    PaperCamera

    Raises
    ------
    ValueError
        If (A1) does not hold (the camera z-axis is tilted from the base z-axis by
        more than ``a1_tol``), if ``K`` has skew, or if ``T_base_camera`` is not rigid.
    """
    K = check_K(K, allow_skew=False)
    T = check_rigid(T_base_camera, "T_base_camera")
    if not f_c > 0:
        raise ValueError(f"f_c must be a positive focal length in mm, got {f_c}")
    R_cb = T[:3, :3].T
    zz = float(np.clip(R_cb[2, 2], -1.0, 1.0))
    tilt = float(np.arccos(abs(zz)))
    if tilt > a1_tol:
        raise ValueError(
            f"assumption (A1) does not hold: the camera z-axis is tilted by {np.degrees(tilt):.6g} deg "
            f"from the base z-axis (tolerance {a1_tol:.3g} rad). Mount the camera with its optical axis "
            f"along +-base z, pass a larger a1_tol to accept the approximation, or use the full "
            f"OpenCV model (cameras.pinhole.project with T_base_camera)"
        )
    s = 1 if zz > 0 else -1
    M = R_cb[:2, :2] @ np.diag([1.0, float(s)])  # == Rot2(phi_c)
    phi_c = float(np.arctan2(M[1, 0], M[0, 0]))
    return PaperCamera(f_c=float(f_c), alpha1=K[1, 1] / f_c, alpha2=K[0, 0] / f_c, phi_c=phi_c, z_sign=s)


def opencv_from_paper(
    cam: PaperCamera,
    principal_point: np.ndarray,
    p_base_camera: np.ndarray = (0.0, 0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV ``K`` and ``T_base_camera`` of a paper camera.

    Parameters
    ----------
    cam : PaperCamera
    principal_point : (2,) float, px
        ``(cx, cy)``; the paper's model does not contain it.
    p_base_camera : (3,) float, mm, base frame
        Camera centre ``p_bc`` (eq 7); the paper's eq 13 takes its x, y as 0.

    Returns
    -------
    K : (3, 3) float, px
        ``[[alpha2 f_c, 0, cx], [0, alpha1 f_c, cy], [0, 0, 1]]``.
    T_base_camera : (4, 4) float
        Rotation ``cam.R_base_camera``, translation ``p_base_camera``.
    """
    cx, cy = np.asarray(principal_point, dtype=float).reshape(2)
    K = np.array([[cam.alpha2 * cam.f_c, 0.0, cx], [0.0, cam.alpha1 * cam.f_c, cy], [0.0, 0.0, 1.0]])
    return K, make_T(cam.R_base_camera, np.asarray(p_base_camera, dtype=float).reshape(3))


def _check_paper_pose(cam: PaperCamera, T_base_camera: np.ndarray, rot_tol: float) -> np.ndarray:
    T = check_rigid(T_base_camera, "T_base_camera")
    err = np.abs(T[:3, :3] - cam.R_base_camera).max()
    if err > rot_tol:
        raise ValueError(
            f"T_base_camera's rotation does not match cam (phi_c={cam.phi_c:.6g} rad, z_sign={cam.z_sign}): "
            f"max element difference {err:.3g} > rot_tol={rot_tol:.3g}; build cam with "
            f"paper_camera_from_opencv(K, T_base_camera)"
        )
    return T


def project_paper(
    cam: PaperCamera, p_base: np.ndarray, T_base_camera: np.ndarray, rot_tol: float = 1e-6
) -> np.ndarray:
    """The paper's image coordinates ``p_v`` of base-frame points (eqs 10-12).

    ``p_v = K_v(z_c) @ (pbar_b - pbar_bc)`` with ``z_c = z_sign * (z_b - z_bc)``.

    Parameters
    ----------
    cam : PaperCamera
    p_base : (N, 3) or (3,) float, mm, base frame
    T_base_camera : (4, 4) float
        Its translation gives ``p_bc``; its rotation must agree with ``cam`` to ``rot_tol``.
    rot_tol : float
        Tolerance on the rotation-matrix elements.

    Returns
    -------
    p_v : (N, 2) or (2,) float, px, paper image frame ``E_v``
        Convert to OpenCV pixels with :func:`paper_image_to_pixels`.
    """
    T = _check_paper_pose(cam, T_base_camera, rot_tol)
    p, single = _points(p_base, 3, "p_base")
    d = p - T[:3, 3]
    z_c = cam.z_sign * d[:, 2]
    Kv = paper_Kv(cam, z_c)
    return _out(np.einsum("nij,nj->ni", Kv, d[:, :2]), single)


def unproject_paper(
    cam: PaperCamera,
    p_v: np.ndarray,
    z_c: np.ndarray | float,
    T_base_camera: np.ndarray,
    rot_tol: float = 1e-6,
) -> np.ndarray:
    """Base-frame points from the paper's image coordinates and depth (eqs 10, 12, 15).

    ``pbar_b = K_v(z_c)^-1 p_v + pbar_bc``, ``z_b = z_bc + z_sign * z_c``.

    Parameters
    ----------
    cam : PaperCamera
    p_v : (N, 2) or (2,) float, px, paper image frame
    z_c : float or (N,) float, mm
        Depth along the optical axis (e.g. from the area law, eq 17), > 0.
    T_base_camera : (4, 4) float
    rot_tol : float

    Returns
    -------
    p_base : (N, 3) or (3,) float, mm, base frame
    """
    T = _check_paper_pose(cam, T_base_camera, rot_tol)
    pv, single = _points(p_v, 2, "p_v")
    z = np.broadcast_to(np.asarray(z_c, dtype=float), (pv.shape[0],))
    Kv = paper_Kv(cam, z)
    xy = np.linalg.solve(Kv, pv[..., None])[..., 0] + T[:2, 3]
    return _out(np.column_stack([xy, T[2, 3] + cam.z_sign * z]), single)


def pixels_to_paper_image(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """OpenCV pixels to the paper's image frame: ``x_v = cy - v``, ``y_v = u - cx``.

    Parameters
    ----------
    uv : (N, 2) or (2,) float, px
    K : (3, 3) float, px (only ``cx, cy`` are used)

    Returns
    -------
    p_v : (N, 2) or (2,) float, px, paper image frame ``E_v``
    """
    K = check_K(K)
    uv, single = _points(uv, 2, "uv")
    return _out(np.column_stack([K[1, 2] - uv[:, 1], uv[:, 0] - K[0, 2]]), single)


def paper_image_to_pixels(p_v: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The paper's image frame to OpenCV pixels: ``u = cx + y_v``, ``v = cy - x_v``.

    Parameters
    ----------
    p_v : (N, 2) or (2,) float, px, paper image frame ``E_v``
    K : (3, 3) float, px (only ``cx, cy`` are used)

    Returns
    -------
    uv : (N, 2) or (2,) float, px
    """
    K = check_K(K)
    pv, single = _points(p_v, 2, "p_v")
    return _out(np.column_stack([K[0, 2] + pv[:, 1], K[1, 2] - pv[:, 0]]), single)
