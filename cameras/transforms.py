"""Rigid transforms with named frames: ``T_a_b`` maps points of frame b into frame a.

Conventions (see ``docs/conventions.md``):

* ``T_a_b`` is a (4, 4) float64 homogeneous matrix, ``p_a = T_a_b @ p_b``.
* Points are (N, 3) arrays in mm; a single point may be given as shape (3,).
* ZYX Euler angles ``phi_zyx = [phi, theta, psi]`` (rad) are the paper's
  roll-pitch-yaw parameterisation: ``R = Rz(phi) @ Ry(theta) @ Rx(psi)``.
  The first angle is the rotation about z (the paper's experiment: pi/9).
* Unit quaternions are scalar first, ``q = [w, x, y, z]`` (the paper's
  ``q(0) = [1, 0, 0, 0]``), and kept with ``w >= 0``.
* Twists and 6-vectors of small motions are ordered ``[v, omega]``
  (translation first, mm then rad), as in the paper's eq 43.
* The 6-parameter pose vector ``x = [x, y, z, phi, theta, psi]`` is the
  paper's eq 2: translation (mm) then ZYX angles (rad).

Everything here is pure numpy/scipy on arrays.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "RIGIDITY_TOL",
    "make_T",
    "invert_T",
    "apply_T",
    "is_rigid",
    "check_rigid",
    "skew",
    "euler_zyx_to_R",
    "R_to_euler_zyx",
    "quat_to_R",
    "R_to_quat",
    "quat_multiply",
    "quat_conjugate",
    "T_from_vec6",
    "vec6_from_T",
    "exp_so3",
    "log_so3",
    "exp_se3",
    "log_se3",
    "adjoint",
    "rotation_angle",
]

#: Tolerance on ``R^T R - I`` and ``det R - 1`` for a matrix to count as rigid.
RIGIDITY_TOL = 1e-6


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build a homogeneous transform.

    Parameters
    ----------
    R : (3, 3) float
        Rotation matrix.
    t : (3,) float, mm
        Translation.

    Returns
    -------
    T : (4, 4) float64
    """
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def invert_T(T_a_b: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: returns ``T_b_a``.

    Parameters
    ----------
    T_a_b : (4, 4) float

    Returns
    -------
    T_b_a : (4, 4) float64
    """
    T_a_b = np.asarray(T_a_b, dtype=float)
    R = T_a_b[:3, :3]
    t = T_a_b[:3, 3]
    return make_T(R.T, -R.T @ t)


def apply_T(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Map points of frame b into frame a.

    Parameters
    ----------
    T_a_b : (4, 4) float
    p_b : (N, 3) or (3,) float, mm

    Returns
    -------
    p_a : same shape as ``p_b``, mm
    """
    T_a_b = np.asarray(T_a_b, dtype=float)
    p_b = np.asarray(p_b, dtype=float)
    return p_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def is_rigid(T: np.ndarray, tol: float = RIGIDITY_TOL) -> bool:
    """True when ``T`` is a (4, 4) finite rigid transform (rotation, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(
        np.allclose(R.T @ R, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
        and np.allclose(T[3], [0, 0, 0, 1], atol=tol)
    )


def check_rigid(T: np.ndarray, name: str = "T", tol: float = RIGIDITY_TOL) -> np.ndarray:
    """Return ``T`` as float64 or raise ``ValueError`` saying how it fails to be rigid."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains NaN or infinity")
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol:
        raise ValueError(f"{name} is not rigid: its rotation is not orthonormal (|R^T R - I| = {err:.3g})")
    if abs(np.linalg.det(R) - 1.0) > tol:
        raise ValueError(f"{name} is not rigid: det(R) = {np.linalg.det(R):.6g}, expected +1 (a reflection?)")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        raise ValueError(f"{name} is not rigid: last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    return T


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``skew(a) @ b == np.cross(a, b)``.

    Parameters
    ----------
    v : (3,) float

    Returns
    -------
    (3, 3) float
    """
    x, y, z = np.asarray(v, dtype=float).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def euler_zyx_to_R(phi_zyx: np.ndarray) -> np.ndarray:
    """Rotation from the paper's ZYX Euler angles ``[phi, theta, psi]`` (rad).

    ``R = Rz(phi) @ Ry(theta) @ Rx(psi)``.
    """
    return Rotation.from_euler("ZYX", np.asarray(phi_zyx, dtype=float).reshape(3)).as_matrix()


def R_to_euler_zyx(R: np.ndarray) -> np.ndarray:
    """ZYX Euler angles ``[phi, theta, psi]`` (rad) of a rotation; ``theta`` in [-pi/2, pi/2]."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock: scipy warns and picks psi = 0
        return Rotation.from_matrix(np.asarray(R, dtype=float)).as_euler("ZYX")


def _canon(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0, -q, q)


def quat_to_R(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``[w, x, y, z]`` (normalised first)."""
    q = np.asarray(q_wxyz, dtype=float)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]]).as_matrix()


def R_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` with ``w >= 0`` of a rotation matrix."""
    q = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()
    return _canon(q[..., [3, 0, 1, 2]])


def quat_multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product ``q1 * q2`` of ``[w, x, y, z]`` quaternions (no normalisation)."""
    w1, v1 = q1[0], np.asarray(q1[1:], dtype=float)
    w2, v2 = q2[0], np.asarray(q2[1:], dtype=float)
    return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion) ``[w, -x, -y, -z]``."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[:1], -q[1:]])


def T_from_vec6(x: np.ndarray) -> np.ndarray:
    """Transform from the paper's pose vector ``[x, y, z, phi, theta, psi]`` (mm, rad, ZYX)."""
    x = np.asarray(x, dtype=float).reshape(6)
    return make_T(euler_zyx_to_R(x[3:]), x[:3])


def vec6_from_T(T: np.ndarray) -> np.ndarray:
    """The paper's pose vector ``[x, y, z, phi, theta, psi]`` (mm, rad, ZYX) of a transform."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[:3, 3], R_to_euler_zyx(T[:3, :3])])


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (rad), by Rodrigues' formula.

    (Plain numpy: this sits in the estimators' inner loops, where scipy's
    ``Rotation.from_rotvec`` costs ten times more per call.)
    """
    w = np.asarray(w, dtype=float).reshape(3)
    th2 = float(w @ w)
    W = skew(w)
    if th2 < 1e-12:
        # Taylor: sin(t)/t = 1 - t^2/6, (1 - cos t)/t^2 = 1/2 - t^2/24
        return np.eye(3) + (1.0 - th2 / 6.0) * W + (0.5 - th2 / 24.0) * (W @ W)
    th = np.sqrt(th2)
    return np.eye(3) + (np.sin(th) / th) * W + ((1.0 - np.cos(th)) / th2) * (W @ W)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector (rad, norm in [0, pi]) of a rotation matrix."""
    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_rotvec()


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Transform of a small motion ``xi = [rho, omega]`` taken as a *decoupled* increment.

    ``exp_se3(xi) = make_T(exp_so3(omega), rho)``: the rotation part is the
    exponential of ``omega`` and the translation is ``rho`` itself. This is the
    retraction used by the estimators and the Kalman filter (see
    ``docs/conventions.md``); it agrees with the group exponential to first
    order, which is all an error-state needs, and keeps covariances of the
    translation directly in mm.
    """
    xi = np.asarray(xi, dtype=float).reshape(6)
    return make_T(exp_so3(xi[3:]), xi[:3])


def log_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`exp_se3`: ``[t, log_so3(R)]``."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[:3, 3], log_so3(T[:3, :3])])


def adjoint(T_a_b: np.ndarray) -> np.ndarray:
    """Adjoint of ``T_a_b`` acting on twists ordered ``[v, omega]`` (paper's eq 43).

    ``Ad = [[R, skew(p) @ R], [0, R]]``, so that a spatial twist of frame b maps
    to frame a as ``V_a = Ad @ V_b``.
    """
    T_a_b = np.asarray(T_a_b, dtype=float)
    R, p = T_a_b[:3, :3], T_a_b[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[:3, 3:] = skew(p) @ R
    Ad[3:, 3:] = R
    return Ad


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of a rotation: the geodesic distance to identity."""
    # the norm of the rotation vector: arccos of the trace loses precision near 0
    return float(np.linalg.norm(log_so3(R)))
